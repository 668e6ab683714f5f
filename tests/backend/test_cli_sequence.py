"""`python -m backend generate --sequence FILE` on a tiny random bundle: one motion of the file's
segments, written as a single generate writes its sample, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_full_bundle

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_tiny_full_bundle(tmp_path_factory.mktemp("cli-seq"))


def _backend(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "backend", *args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300
    )


def test_a_sequence_file_becomes_one_motion_written_like_a_sample(bundle, tmp_path):
    from backend.sequence import generate_sequence

    shot = tmp_path / "shot.txt"
    shot.write_text("# a shot\n2.5\ta person walks forward\n\n1.55\ta person waves\n11\ta person walks in a circle\n")
    result = _backend(
        "generate",
        "--sequence",
        str(shot),
        "--seed",
        "2",
        "--bundle",
        str(bundle),
        "--out",
        str(tmp_path / "shot.npy"),
        "--bvh",
        str(tmp_path / "shot.bvh"),
    )
    assert result.returncode == 0, result.stderr
    assert [line for line in result.stderr.splitlines() if line.startswith("segment")] == [
        "segment 1 of 3 made",
        "segment 2 of 3 made",
        "segment 3 of 3 made",
    ]
    report = json.loads(result.stdout)
    joints = np.load(tmp_path / "shot.npy")
    assert joints.dtype == np.float32 and joints.shape == (301, 22, 3)  # 15.05 s at 20 fps
    assert report["shape"] == [301, 22, 3] and report["frames"] == 301 and report["fps"] == 20.0
    assert report["files"] == [str(tmp_path / "shot.npy"), str(tmp_path / "shot.bvh")]
    assert report["segments"] == [
        {"text": "a person walks forward", "seconds": 2.5, "start": 0, "end": 50},
        {"text": "a person waves", "seconds": 1.55, "start": 50, "end": 81},
        {"text": "a person walks in a circle", "seconds": 11.0, "start": 81, "end": 301},
    ]
    assert report["seeds"] == [2] and report["guidance"] == 4.0 and report["iterations"] == 4
    assert report["foot_lock"] is True
    bvh = (tmp_path / "shot.bvh").read_text()
    assert bvh.startswith("HIERARCHY") and "Frames: 301" in bvh
    expected = generate_sequence(
        Engine(bundle, device="cpu", batching=False), [(s["text"], s["seconds"]) for s in report["segments"]], seed=2
    )
    np.testing.assert_allclose(joints, expected.joints, atol=1e-5)


@pytest.mark.parametrize(
    "lines,args,words",
    [
        ("2\twalks\nthree\twaves\n", [], "line 2: 'three' is not a number of seconds"),
        ("2 walks\n", [], "line 1: expected seconds, a tab and the prompt"),
        ("# nothing\n", [], "at least one segment"),
        ("2\twalks\n# why\n0.2\twaves\n", [], "line 3: 0.2 s is shorter than the 0.4 s a segment needs"),
        ("2\twalks\n2\t  \n", [], "line 2: the text is empty"),
        ("9.8\twalks\n" * 31, [], "more than the 300 s"),
        ("2\twalks\n" * 65, [], "more than the 64"),
        ("2\twalks\n", ["--samples", "2"], "--samples does not apply to --sequence"),
        ("2\twalks\n", ["--seconds", "4"], "--seconds does not apply to --sequence"),
        ("2\twalks\n", ["a person walks"], "give TEXT or --sequence FILE, not both"),
    ],
)
def test_bad_sequences_exit_2_naming_the_problem_and_write_nothing(bundle, tmp_path, lines, args, words):
    shot = tmp_path / "shot.txt"
    shot.write_text(lines)
    result = _backend(
        "generate", "--sequence", str(shot), *args, "--bundle", str(bundle), "--out", str(tmp_path / "x.npy")
    )
    assert result.returncode == 2 and words in result.stderr and len(result.stderr.splitlines()) == 1, result.stderr
    assert not (tmp_path / "x.npy").exists()


def test_neither_text_nor_a_sequence_and_a_missing_file_are_named(bundle, tmp_path):
    result = _backend("generate", "--bundle", str(bundle), "--out", str(tmp_path / "x.npy"))
    assert result.returncode == 2 and "give TEXT, or --sequence FILE" in result.stderr
    result = _backend(
        "generate", "--sequence", str(tmp_path / "gone.txt"), "--bundle", str(bundle), "--out", str(tmp_path / "x.npy")
    )
    assert result.returncode == 2 and "gone.txt: No such file" in result.stderr, result.stderr
