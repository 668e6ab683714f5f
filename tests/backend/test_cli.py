"""`python -m backend generate` and `caption` on a tiny random bundle: the docs/design.md shapes, BVH
files, seeds that reproduce the engine's samples, captions that are the engine's, one-line errors
with exit code 2, and `python -m training bundle --m2t` (the old `backend bundle` spelling refused)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_bundle, make_tiny_full_bundle

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    return make_tiny_full_bundle(root, with_m2t=True), make_tiny_bundle(root / "plain")


def _backend(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "backend", *args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=180
    )


def test_generate_one_and_several_samples_with_bvh(bundles, tmp_path):
    full, _ = bundles
    one = _backend(
        "generate",
        "a person walks",
        "--seconds",
        "2",
        "--seed",
        "4",
        "--bundle",
        str(full),
        "--out",
        str(tmp_path / "one.npy"),
        "--bvh",
        str(tmp_path / "one.bvh"),
    )
    assert one.returncode == 0, one.stderr
    joints = np.load(tmp_path / "one.npy")
    assert joints.shape == (40, 22, 3) and joints.dtype == np.float32
    assert (tmp_path / "one.bvh").read_text().startswith("HIERARCHY")
    expected = Engine(full, device="cpu", batching=False).generate("a person walks", seconds=2, seed=4)[0]
    np.testing.assert_allclose(joints, expected.samples[0].joints, atol=1e-4)

    several = _backend(
        "generate",
        "a man jumps",
        "--frames",
        "24",
        "--samples",
        "3",
        "--guidance",
        "0",
        "--iterations",
        "2",
        "--bundle",
        str(full),
        "--out",
        str(tmp_path / "m.npy"),
        "--bvh",
        str(tmp_path / "m.bvh"),
    )
    assert several.returncode == 0, several.stderr
    report = json.loads(several.stdout)
    assert report["seeds"] == [0, 1, 2] and report["guidance"] == 0 and report["iterations"] == 2
    assert np.load(tmp_path / "m.npy").shape == (3, 24, 22, 3)
    assert all((tmp_path / f"m_{i}.bvh").is_file() for i in range(3))
    assert len(report["matches"]) == 3 and report["match_threshold"] is None  # printed unranked too

    ranked = _backend(
        "generate",
        "a man jumps",
        "--frames",
        "24",
        "--samples",
        "3",
        "--guidance",
        "0",
        "--iterations",
        "2",
        "--rank",
        "--bundle",
        str(full),
        "--out",
        str(tmp_path / "r.npy"),
    )
    assert ranked.returncode == 0, ranked.stderr
    report = json.loads(ranked.stdout)
    assert sorted(report["seeds"]) == [0, 1, 2] and report["matches"] == sorted(report["matches"], reverse=True)
    unranked = np.load(tmp_path / "m.npy")
    for row, seed in enumerate(report["seeds"]):  # the same samples, best first
        np.testing.assert_allclose(np.load(tmp_path / "r.npy")[row], unranked[seed], atol=1e-5)


def test_no_foot_lock_writes_the_fitted_joints(bundles, tmp_path):
    from backend.motion.features import bone_lengths
    from backend.motion.skeleton import T2M

    full, _ = bundles
    engine = Engine(full, device="cpu", batching=False)
    for flags, foot_lock in (([], True), (["--no-foot-lock"], False)):
        out = tmp_path / f"walk_{foot_lock}.npy"
        result = _backend(
            "generate",
            "a person walks",
            "--frames",
            "40",
            "--seed",
            "3",
            *flags,
            "--bundle",
            str(full),
            "--out",
            str(out),
            "--bvh",
            str(out.with_suffix(".bvh")),
        )
        assert result.returncode == 0, result.stderr
        assert json.loads(result.stdout)["foot_lock"] is foot_lock
        joints = np.load(out)
        expected = engine.generate("a person walks", frames=40, seed=3, foot_lock=foot_lock)[0].samples[0].joints
        np.testing.assert_allclose(joints, expected, atol=1e-5)
        lengths = bone_lengths(joints.astype(np.float64))[:, 1:]
        assert np.abs(lengths - np.asarray(T2M.bone_lengths)[1:]).max() < 1e-3  # fitted either way
    assert "--no-foot-lock" in _backend("generate", "--help").stdout


def test_generate_in_bf16_is_the_engines_bf16_sample(bundles, tmp_path):
    full, _ = bundles
    result = _backend(
        "generate",
        "a man jumps",
        "--frames",
        "40",
        "--seed",
        "2",
        "--precision",
        "bf16",
        "--bundle",
        str(full),
        "--out",
        str(tmp_path / "half.npy"),
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["precision"] == "bf16"
    engine = Engine(full, device="cpu", batching=False, precision="bf16")
    assert engine.info()["precision"] == "bf16"
    expected = engine.generate("a man jumps", frames=40, seed=2)[0]
    np.testing.assert_allclose(np.load(tmp_path / "half.npy"), expected.samples[0].joints, atol=1e-4)
    with pytest.raises(ValueError, match="precision must be one of"):
        Engine(full, device="cpu", precision="fp16")


@pytest.mark.parametrize(
    "args,words",
    [
        (["--frames", "62"], "multiple of 4"),
        (["--seconds", "12"], "seconds"),
        (["--seconds", "1", "--frames", "20"], "not allowed with"),
        (["--samples", "0"], "--samples"),
        (["--frames", "many"], "invalid int"),
        (["--precision", "fp16"], "invalid choice"),
    ],
)
def test_generate_bad_arguments_exit_2(bundles, tmp_path, args, words):
    full, _ = bundles
    result = _backend("generate", "a person walks", *args, "--bundle", str(full), "--out", str(tmp_path / "x.npy"))
    assert result.returncode == 2 and words in result.stderr, result.stderr
    assert not (tmp_path / "x.npy").exists()


def test_generate_errors_name_the_problem(bundles, tmp_path):
    full, plain = bundles
    result = _backend("generate", "a person walks", "--bundle", str(plain), "--out", str(tmp_path / "x.npy"))
    assert result.returncode == 2 and "no t2m stage" in result.stderr
    result = _backend("generate", "  ", "--bundle", str(full), "--out", str(tmp_path / "x.npy"))
    assert result.returncode == 2 and "TEXT is empty" in result.stderr
    result = _backend("generate", "a person walks", "--bundle", str(full), "--out", str(tmp_path / "x.txt"))
    assert result.returncode == 2 and ".npy" in result.stderr
    result = _backend("generate", "--help")
    assert result.returncode == 0 and "--seconds" in result.stdout and "--bvh" in result.stdout


# -- caption -----------------------------------------------------------------------------------------
def _walk(frames: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (
        np.cumsum(rng.normal(0, 0.01, size=(frames, 22, 3)), axis=0) + np.linspace(0, 1.5, 22)[None, :, None]
    ).astype(np.float32)


def test_caption_prints_the_engines_captions(bundles, tmp_path):
    full, _ = bundles
    engine = Engine(full, device="cpu", batching=False)
    several = np.stack([_walk(30, 0), _walk(30, 1)])
    np.save(tmp_path / "several.npy", several)
    result = _backend("caption", str(tmp_path / "several.npy"), "--bundle", str(full))
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == engine.caption(list(several))  # the bundle's default beams
    features = np.random.default_rng(2).normal(size=(40, 263)).astype(np.float32)
    np.save(tmp_path / "features.npy", features)
    result = _backend("caption", str(tmp_path / "features.npy"), "--beams", "1", "--bundle", str(full))
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == engine.caption([features], beams=1)


def test_caption_errors_name_the_problem(bundles, tmp_path):
    full, plain = bundles
    np.save(tmp_path / "walk.npy", _walk(30, 0))
    result = _backend("caption", str(tmp_path / "walk.npy"), "--bundle", str(plain))
    assert result.returncode == 2 and "no m2t stage" in result.stderr, result.stderr
    np.save(tmp_path / "flat.npy", np.zeros((30, 66), dtype=np.float32))
    result = _backend("caption", str(tmp_path / "flat.npy"), "--bundle", str(full))
    assert result.returncode == 2 and "shape (30, 66)" in result.stderr and "(T, 22, 3)" in result.stderr
    result = _backend("caption", str(tmp_path / "absent.npy"), "--bundle", str(full))
    assert result.returncode == 2 and "absent.npy: file not found" in result.stderr
    result = _backend("caption", str(tmp_path / "walk.npy"), "--beams", "0", "--bundle", str(full))
    assert result.returncode == 2 and "--beams" in result.stderr


def test_bundle_command_takes_an_m2t_run_and_lives_with_training(bundles, tmp_path):
    full, _ = bundles
    root = full.parent
    arguments = ("--vq", str(root / "vq-0"), "--lamp", str(root / "lamp-0"), "--m2t", str(root / "m2t-0"))
    result = subprocess.run(
        [sys.executable, "-m", "training", "bundle", *arguments, "--out", str(tmp_path / "with-m2t")],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["stages"] == ["lamp", "m2t", "vq"] and info["missing_stages"] == ["t2m"]
    assert info["llm"]["path"] == str((root / "tiny-llm").resolve())

    # the old spelling names the new one in one line, and writes nothing
    moved = _backend("bundle", *arguments, "--out", str(tmp_path / "old-spelling"))
    assert moved.returncode == 2 and moved.stdout == ""
    assert moved.stderr.strip().splitlines() == [
        "error: `python -m backend bundle` moved to `python -m training bundle` (same arguments)"
    ]
    assert not (tmp_path / "old-spelling").exists()


def test_serve_refuses_a_port_it_cannot_have_with_exit_2(bundles):
    import socket

    full, _ = bundles
    result = _backend("serve", "--port", "99999", "--bundle", str(full))
    assert result.returncode == 2 and "--port must be 0" in result.stderr and "Traceback" not in result.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        result = _backend("serve", "--port", str(port), "--bundle", str(full))
    assert result.returncode == 2 and f"port {port}" in result.stderr and "Traceback" not in result.stderr


def test_generate_refuses_an_output_it_cannot_write_before_generating(bundles, tmp_path):
    full, _ = bundles
    result = _backend("generate", "a person walks", "--bundle", str(full), "--out", str(tmp_path / "nowhere" / "x.npy"))
    assert result.returncode == 2 and "does not exist" in result.stderr and "Traceback" not in result.stderr
    result = _backend(
        "generate", "a person walks", "--bundle", str(full), "--out", str(tmp_path / "x.npy"), "--bvh", str(tmp_path)
    )
    assert result.returncode == 2 and "is a folder" in result.stderr
    result = _backend("generate", "walk \udcff", "--bundle", str(full), "--out", str(tmp_path / "x.npy"))
    assert result.returncode == 2 and "surrogate" in result.stderr
    assert not (tmp_path / "x.npy").exists()
