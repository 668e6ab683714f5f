"""`python -m backend generate` on a tiny random bundle: a counted prompt asked for longer than its
estimate is held (and says so), and `TEXT --path FILE` makes locomotion along the file's polyline
(the tiny bundle's motion is noise, but it travels at ~2.5 m/s: enough to be warped onto a path).
One-line errors with exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from backend.count_hold import STANDING
from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_full_bundle

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_tiny_full_bundle(tmp_path_factory.mktemp("cli-path"))


@pytest.fixture(scope="module")
def engine(bundle, one_thread):
    engine = Engine(bundle, device="cpu", batching=False)
    yield engine
    engine.close()


def _backend(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "backend", *args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300
    )


def test_a_count_asked_for_longer_than_its_estimate_is_held_and_said(bundle, engine, tmp_path):
    from backend.count_hold import generate_count_hold

    estimate = engine.estimate_frames(["a person jumps twice"])[0]
    result = _backend(
        "generate",
        "a person jumps twice",
        "--seconds",
        "9",
        "--seed",
        "2",
        "--bundle",
        str(bundle),
        "--out",
        str(tmp_path / "jumps.npy"),
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    hold = report["count_hold"]
    assert hold["held"] is True and hold["requested_seconds"] == 9.0
    assert hold["estimated_seconds"] == pytest.approx(estimate / 20)
    assert [(s["text"], s["start"], s["end"]) for s in hold["segments"]] == [
        ("a person jumps twice", 0, estimate),
        (STANDING, estimate, 180),
    ]
    assert f"count held: {hold['reason']}" in result.stderr.splitlines()
    joints = np.load(tmp_path / "jumps.npy")
    assert joints.shape == (180, 22, 3) and report["frames"] == 180  # the length asked for, exactly
    np.testing.assert_allclose(
        joints, generate_count_hold(engine, "a person jumps twice", 9.0, seed=2).joints, atol=1e-6
    )


def test_a_prompt_without_a_count_fills_the_time_as_before(bundle, engine, tmp_path):
    result = _backend(
        "generate",
        "a person walks",
        "--seconds",
        "9",
        "--seed",
        "2",
        "--bundle",
        str(bundle),
        "--out",
        str(tmp_path / "walk.npy"),
    )
    assert result.returncode == 0, result.stderr
    hold = json.loads(result.stdout)["count_hold"]
    assert hold["held"] is False and hold["reason"] == "no count or end: the prompt fills the time"
    assert "count held" not in result.stderr
    today = engine.generate(["a person walks"], seconds=9.0, seed=2)[0].samples[0].joints
    np.testing.assert_allclose(np.load(tmp_path / "walk.npy"), today, atol=1e-6)
    # without a length: the estimate, and nothing to hold
    result = _backend("generate", "a person jumps twice", "--bundle", str(bundle), "--out", str(tmp_path / "j.npy"))
    assert result.returncode == 0 and json.loads(result.stdout)["count_hold"] is None


def test_a_path_file_becomes_locomotion_along_it(bundle, engine, tmp_path):
    from backend.follow_path import generate_path_follow, read_path_file
    from backend.motion.path_follow import path_deviation

    z = np.linspace(0.0, 8.0, 81)
    points = np.stack([1.5 * np.sin(2 * np.pi * z / 8.0), np.zeros_like(z), z], axis=-1)  # an S, x y z (Y up)
    path = tmp_path / "s.txt"
    path.write_text("# an S curve\n" + "\n".join(f"{x:.4f} {y:.1f}, {zz:.4f}" for x, y, zz in points) + "\n")
    result = _backend(
        "generate",
        "a person walks",
        "--path",
        str(path),
        "--seed",
        "4",
        "--bundle",
        str(bundle),
        "--out",
        str(tmp_path / "s.npy"),
        "--bvh",
        str(tmp_path / "s.bvh"),
    )
    assert result.returncode == 0, result.stderr
    steps = [line for line in result.stderr.splitlines() if line.startswith("step ")]
    assert steps[0].startswith("step 1 of ") and steps[0].endswith("(the speed probe)") and len(steps) >= 2
    report = json.loads(result.stdout)
    joints = np.load(tmp_path / "s.npy")
    assert joints.dtype == np.float32 and joints.shape == (report["frames"], 22, 3)
    assert report["path_length"] == pytest.approx(
        float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))), rel=1e-4
    )
    assert report["speed"] > 0.2 and report["seeds"] == [4] and report["reached_end"] is True
    assert np.linalg.norm(joints[0, 0, [0, 2]] - points[0, [0, 2]]) < 0.15  # starts at the first point
    assert path_deviation(joints, points) < 0.1  # the pelvis on the path (RMS, metres)
    assert "Frames: " + str(report["frames"]) in (tmp_path / "s.bvh").read_text()
    written = read_path_file(path.read_text())  # the file's points (rounded to 0.1 mm)
    np.testing.assert_allclose(written, points, atol=1e-4)
    expected = generate_path_follow(engine, "a person walks", written, seed=4)
    np.testing.assert_allclose(joints, expected.joints, atol=1e-5)


@pytest.mark.parametrize(
    "content,args,words",
    [
        ("0 0\n0 0 1\n", [], "--path {path}: line 2: 3 numbers, but line 1 has 2"),
        ("0 0\n1 x\n", [], "line 2: '1 x' holds something that is not a number"),
        ("0 0 0 0\n", [], "line 1: expected `x z` or `x y z`"),
        ("# nothing\n1 1\n", [], "1 point(s); a path needs at least 2"),
        ("1 1\n1 1\n", [], "at least 2 distinct points"),
        ("0 0\nnan 1\n", [], "line 2: 'nan 1' holds NaN or inf"),
        ("0 0\n0 2000\n", [], "more than the 300 s a motion may last"),
        ("0 0\n0 5\n", ["--seconds", "4"], "--seconds does not apply to --path"),
        ("0 0\n0 5\n", ["--samples", "2"], "--samples does not apply to --path"),
    ],
)
def test_bad_paths_are_one_line_errors(bundle, tmp_path, content, args, words):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    result = _backend(
        "generate",
        "a person walks",
        "--path",
        str(path),
        *args,
        "--bundle",
        str(bundle),
        "--out",
        str(tmp_path / "x.npy"),
    )
    assert result.returncode == 2, result.stderr
    line = result.stderr.strip()
    assert line.startswith("error: ") and "\n" not in line and words.format(path=path) in line, line
    assert not (tmp_path / "x.npy").exists()


def test_a_missing_path_file_and_a_missing_text_are_named(bundle, tmp_path):
    result = _backend(
        "generate",
        "a person walks",
        "--path",
        str(tmp_path / "none.txt"),
        "--out",
        str(tmp_path / "x.npy"),
        "--bundle",
        str(bundle),
    )
    assert result.returncode == 2 and f"--path {tmp_path / 'none.txt'}: No such file" in result.stderr
    (tmp_path / "p.txt").write_text("0 0\n0 3\n")
    result = _backend("generate", "--path", str(tmp_path / "p.txt"), "--out", str(tmp_path / "x.npy"))
    assert result.returncode == 2 and "--path FILE needs TEXT" in result.stderr
