"""`python -m lamp_blender.headless.batch --prompt P --path FILE` (a polyline in Blender's frame, Z up) and the
count hold of `--seconds`, run as users run it (bpy module), starting and stopping its own backend
with a tiny bundle; arguments that do not go with a path refused with exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "LAMP_BACKEND_PYTHON": sys.executable}


def _run(arguments: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lamp_blender.headless.batch", *arguments],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_a_path_file_becomes_one_action_along_it(bpy, tiny_backend_files, tmp_path):
    pytest.importorskip("torch", reason="the backend needs torch")
    from backend.follow_path import generate_path_follow
    from backend.service.engine import Engine
    from lamp_blender import path_motion, retarget, rig

    bundle, _ = tiny_backend_files
    ys = np.linspace(0.0, 8.0, 41)
    world = np.stack([1.5 * np.sin(2 * np.pi * ys / 8.0), ys], axis=-1)  # an S along +Y, on the ground
    path = tmp_path / "s.txt"
    path.write_text("# x y (Z up)\n" + "\n".join(f"{x:.5f} {y:.5f}" for x, y in world) + "\n", encoding="utf-8")
    out = tmp_path / "walk.blend"
    completed = _run(
        [
            "--prompt",
            "a person walks",
            "--path",
            str(path),
            "--seed",
            "6",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--joints",
            str(tmp_path / "walk.npy"),
            "--summary",
            str(tmp_path / "w.json"),
        ]
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    assert "[path] 'a person walks' along " in completed.stdout and "step(s) made" in completed.stdout
    sent = path_motion.checked_path(path_motion.read_path_text(path.read_text()), (0.0, 0.0, 0.0))
    expected = generate_path_follow(Engine(bundle, device="cpu", batching=False), "a person walks", sent, seed=6)
    frames = len(expected.joints)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    try:
        assert sorted(bpy.data.actions.keys()) == ["a person walks"]  # ONE action
        action = bpy.data.actions[0]
        assert action["lamp_prompt"] == "a person walks" and action["lamp_path_curve"] == "s.txt"
        assert action["lamp_frames"] == frames and action["lamp_seed"] == 6
        assert action["lamp_path_length"] == pytest.approx(expected.path_length, rel=1e-6)
        obj = next(o for o in bpy.data.objects if o.type == "ARMATURE")
        back = rig.read_joints(obj, action)
        np.testing.assert_allclose(back[:, 0], expected.joints[:, 0], atol=1e-3)  # the root on the path
        pelvis = retarget.z_up_from_y_up(back[:, 0])[:, :2]
        nearest = np.min(np.linalg.norm(pelvis[:, None] - world[None], axis=-1), axis=1)
        assert np.sqrt(np.mean(nearest**2)) < 0.1  # in Blender's frame, along the file's S
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)
    np.testing.assert_allclose(np.load(tmp_path / "walk.npy"), expected.joints, atol=1e-5)
    summary = json.loads((tmp_path / "w.json").read_text())
    assert summary["path"]["file"] == str(path.absolute()) and summary["path"]["reached_end"] is True
    assert summary["path"]["path_length"] == pytest.approx(expected.path_length, rel=1e-6)


def test_seconds_longer_than_the_estimate_hold_a_count(bpy, tiny_backend_files, tmp_path):
    pytest.importorskip("torch", reason="the backend needs torch")
    from backend.service.engine import Engine

    bundle, _ = tiny_backend_files
    estimate = Engine(bundle, device="cpu", batching=False).estimate_frames(["a person jumps twice"])[0]
    out = tmp_path / "jumps.blend"
    completed = _run(
        [
            "--prompt",
            "a person jumps twice",
            "--prompt",
            "a person walks",
            "--seconds",
            "9",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--summary",
            str(tmp_path / "j.json"),
        ]
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    assert (
        f"[1/2] count held: count: {estimate / 20:g} s as estimated, then 'a person stands still'" in completed.stdout
    )
    assert "[2/2] count held" not in completed.stdout
    summary = json.loads((tmp_path / "j.json").read_text())
    jumps, walks = summary["actions"]
    assert jumps["count_hold"]["held"] is True and jumps["frames"] == 180
    assert walks["count_hold"]["held"] is False and walks["frames"] == 180
    bpy.ops.wm.open_mainfile(filepath=str(out))
    try:
        action = bpy.data.actions[jumps["name"]]
        assert bool(action["lamp_count_held"]) is True and action["lamp_count_hold"].startswith("count: ")
        assert action["lamp_estimated_seconds"] == pytest.approx(estimate / 20)
        assert bool(bpy.data.actions[walks["name"]]["lamp_count_held"]) is False
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)


@pytest.mark.parametrize(
    "arguments,words",
    [
        (["--prompt", "a person walks", "--seconds", "4"], "--seconds does not go with --path"),
        (["--prompt", "a person walks", "--samples", "2"], "--samples does not go with --path"),
        (["--prompt", "a person walks", "--caption"], "--caption does not go with --path"),
        (["--prompt", "a person walks", "--prompt", "a person jogs"], "--path needs exactly one --prompt"),
        ([], "--path needs exactly one --prompt"),
    ],
)
def test_arguments_that_do_not_go_with_a_path_are_refused(bpy, tmp_path, arguments, words):
    path = tmp_path / "p.txt"
    path.write_text("0 0\n0 3\n")
    completed = _run([*arguments, "--path", str(path), "--out", str(tmp_path / "x.blend")])
    assert completed.returncode == 2 and words in completed.stderr, completed.stderr
    assert not (tmp_path / "x.blend").exists()


@pytest.mark.parametrize(
    "content,words",
    [
        ("0 0\n0 0 0\n", "line 2: 3 numbers, but line 1 has 2"),
        ("0 0\n", "1 point(s); a path needs at least 2"),
        ("0 0\n0 1200\n", "1200.0 m long on the ground"),
    ],
)
def test_bad_path_files_are_named(bpy, tmp_path, content, words):
    path = tmp_path / "p.txt"
    path.write_text(content)
    completed = _run(["--prompt", "a person walks", "--path", str(path), "--out", str(tmp_path / "x.blend")])
    assert completed.returncode == 2 and f"--path {path}: " in completed.stderr and words in completed.stderr, (
        completed.stderr
    )
