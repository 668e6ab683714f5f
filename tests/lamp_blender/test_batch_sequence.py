"""`python -m lamp_blender.headless.batch --sequence FILE`, run as users run it (bpy module), starting and stopping
its own backend with a tiny bundle: one action of the file's prompts, its files and summary, and
arguments that do not go with a sequence refused with exit code 2."""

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
SHOT = "# a shot\n2\ta person walks forward\n1.55\ta person waves\n\n3.5\ta person sits down\n"


def _run(arguments: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lamp_blender.headless.batch", *arguments],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _bvh_frames(path: Path) -> int:
    return next(int(line.split()[1]) for line in path.read_text().splitlines() if line.startswith("Frames:"))


def test_a_sequence_file_becomes_one_action_with_its_segments(bpy, tiny_backend_files, tmp_path):
    pytest.importorskip("torch", reason="the backend needs torch")
    from backend.sequence import generate_sequence
    from backend.service.engine import Engine

    bundle, _ = tiny_backend_files
    shot = tmp_path / "shot.txt"
    shot.write_text(SHOT, encoding="utf-8")
    out = tmp_path / "shot.blend"
    completed = _run(
        [
            "--sequence",
            str(shot),
            "--seed",
            "4",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--bvh",
            str(tmp_path / "shot.bvh"),
            "--joints",
            str(tmp_path / "shot.npy"),
            "--summary",
            str(tmp_path / "shot.json"),
        ]
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    assert "[sequence] generating 3 segment(s), 7.05 s" in completed.stdout
    assert "[sequence] 3 of 3 segment(s) made" in completed.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    try:
        assert sorted(bpy.data.actions.keys()) == ["a person walks forward (+2)"]  # ONE action
        action = bpy.data.actions[0]
        prompts = ["a person walks forward", "a person waves", "a person sits down"]
        assert list(action["lamp_segment_prompts"]) == prompts
        assert list(action["lamp_segment_starts"]) == [1, 41, 72] and action["lamp_frames"] == 141
        assert list(action["lamp_segment_seconds"]) == pytest.approx([2.0, 1.55, 3.5])
        assert action["lamp_seed"] == 4 and action["lamp_sequence_source"] == "file"
        assert tuple(action.frame_range) == (1.0, 141.0)
        scene = bpy.context.scene
        assert (scene.render.fps, scene.frame_start, scene.frame_end) == (20, 1, 141)
        assert [o.animation_data.action.name for o in bpy.data.objects if o.animation_data] == [action.name]
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)
    assert _bvh_frames(tmp_path / "shot.bvh") == 141
    joints = np.load(tmp_path / "shot.npy")
    expected = generate_sequence(
        Engine(bundle, device="cpu", batching=False),
        [("a person walks forward", 2.0), ("a person waves", 1.55), ("a person sits down", 3.5)],
        seed=4,
    )
    np.testing.assert_allclose(joints, expected.joints, atol=1e-5)  # the backend's sequence, as it made it
    summary = json.loads((tmp_path / "shot.json").read_text())
    assert summary["frames"] == 141 and summary["seed"] == 4
    assert summary["prompt"] == "a person walks forward, then a person waves, then a person sits down"
    assert summary["segments"] == [
        {"prompt": "a person walks forward", "seconds": 2.0, "start_frame": 1, "frames": 40},
        {"prompt": "a person waves", "seconds": 1.55, "start_frame": 41, "frames": 31},
        {"prompt": "a person sits down", "seconds": 3.5, "start_frame": 72, "frames": 70},
    ]
    assert sorted(summary["files"]) == ["blend", "bvh", "joints"]


@pytest.mark.parametrize(
    "extra,lines,message",
    [
        (["--prompt", "a person walks"], SHOT, "--prompt does not go with --sequence"),
        (["--seconds", "4"], SHOT, "--seconds does not go with --sequence"),
        (["--samples", "2"], SHOT, "--samples does not go with --sequence"),
        (["--caption"], SHOT, "--caption does not go with --sequence"),
        ([], "2\ta person walks\n0.2\ta person waves\n", "line 2: 0.20 s is shorter than the 0.4 s"),
        ([], "2 a person walks\n", "line 1: expected seconds, a tab and the prompt"),
        ([], "9.8\twalks\n" * 31, "the segments last 303.8 s: a sequence lasts at most 300 s"),
        ([], "# nothing\n", "a sequence needs at least one segment"),
    ],
)
def test_what_does_not_go_with_a_sequence_exits_2_with_one_line(tmp_path, extra, lines, message):
    shot = tmp_path / "shot.txt"
    shot.write_text(lines, encoding="utf-8")
    completed = _run(["--sequence", str(shot), *extra, "--out", str(tmp_path / "x.blend")])
    assert completed.returncode == 2, completed.stderr
    assert message in completed.stderr and len(completed.stderr.strip().splitlines()) == 1, completed.stderr
    assert not (tmp_path / "x.blend").exists()


def test_a_missing_sequence_file_is_named(tmp_path):
    completed = _run(["--sequence", str(tmp_path / "gone.txt"), "--out", str(tmp_path / "x.blend")])
    assert (
        completed.returncode == 2 and "--sequence " in completed.stderr and "gone.txt: No such file" in completed.stderr
    ), completed.stderr
