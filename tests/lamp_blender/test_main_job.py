"""The main job (`./lamp`'s Python part, `python -m lamp_blender.headless.main_job`) end to end with a tiny full
bundle given as LAMP_BUNDLE: it starts a real backend, writes the .blend, BVH, joints, preview and
summary into LAMP_OUT, and the .blend opens in bpy with the armature animated by the generated joints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lamp_blender.headless.main_job import DEFAULT_PROMPT, NO_CAPTION_LINE, slug

pytest.importorskip("torch", reason="the backend needs torch")

REPO = Path(__file__).resolve().parents[2]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _run_main_job(arguments: list[str], bundle: Path, out: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "OMP_WAIT_POLICY": "PASSIVE",
        "LAMP_BACKEND_PYTHON": sys.executable,
        "LAMP_BUNDLE": str(bundle),
        "LAMP_OUT": str(out),
    }
    return subprocess.run(
        [sys.executable, "-m", "lamp_blender.headless.main_job", *arguments],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _bvh_frames(path: Path) -> int:
    return next(int(line.split()[1]) for line in path.read_text().splitlines() if line.startswith("Frames:"))


def test_slug_names_files_after_the_prompt():
    assert slug(DEFAULT_PROMPT) == "a_person_walks_forward_then_waves_with_the_right_hand"
    assert slug("  Jump!! twice ") == "jump_twice"
    assert slug("¿?") == "motion"
    long = slug("walk " * 40)
    assert len(long) <= 60 and long.startswith("walk_walk") and not long.endswith("_")


def test_the_default_prompt_gives_an_animated_blend_a_bvh_a_preview_and_a_summary(bpy, tiny_backend_files, tmp_path):
    from lamp_blender import rig

    bundle, _ = tiny_backend_files
    out = tmp_path / "out"
    completed = _run_main_job([], bundle, out, cwd=tmp_path)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-2000:]
    name = slug(DEFAULT_PROMPT)
    files = {
        kind: out / f"{name}{suffix}"
        for kind, suffix in (
            ("blend", ".blend"),
            ("bvh", ".bvh"),
            ("joints", ".npy"),
            ("preview", ".png"),
            ("summary", ".json"),
        )
    }
    for path in files.values():  # every file is printed where it went
        assert path.is_file() and str(path) in completed.stdout, path
    assert f"caption: {NO_CAPTION_LINE}" in completed.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in files.values())  # no temporary files

    joints = np.load(files["joints"])
    assert joints.dtype == np.float32 and joints.ndim == 3 and joints.shape[1:] == (22, 3)
    frames = len(joints)
    summary = json.loads(files["summary"].read_text())
    assert {k: summary[k] for k in ("prompt", "seed", "frames", "fps", "caption")} == {
        "prompt": DEFAULT_PROMPT,
        "seed": 0,
        "frames": frames,
        "fps": 20.0,
        "caption": None,
    }
    assert summary["files"] == {kind: str(path) for kind, path in files.items()}
    assert [a["prompt"] for a in summary["actions"]] == [DEFAULT_PROMPT]
    assert _bvh_frames(files["bvh"]) == frames
    assert files["preview"].read_bytes()[:8] == PNG_SIGNATURE and files["preview"].stat().st_size > 10_000

    bpy.ops.wm.open_mainfile(filepath=str(files["blend"]))
    try:
        armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
        assert [o.name for o in armatures] == [rig.ARMATURE_NAME]
        obj = armatures[0]
        action = obj.animation_data.action
        assert action is not None and action.use_fake_user
        assert action["lamp_prompt"] == DEFAULT_PROMPT and action["lamp_frames"] == frames
        assert "lamp_caption" not in action.keys()  # the tiny bundle cannot caption
        scene = bpy.context.scene
        assert scene.render.fps == 20 and scene.frame_end - scene.frame_start + 1 == frames
        posed = rig.read_joints(obj, action)
        assert posed.shape == joints.shape
        # the pelvis follows the generated root exactly; the limbs move (the armature is animated)
        np.testing.assert_allclose(posed[:, 0], joints[:, 0], atol=1e-5)
        assert np.ptp(posed[:, 1:], axis=0).max() > 1e-3
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)


def test_a_given_prompt_and_seed_name_the_files_and_a_missing_bundle_exits_2(tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    out = tmp_path / "given"
    completed = _run_main_job(["a", "person", "jumps", "--seed", "5", "--seconds", "2"], bundle, out, cwd=tmp_path)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-2000:]
    summary = json.loads((out / "a_person_jumps.json").read_text())
    assert (summary["prompt"], summary["seed"], summary["frames"]) == ("a person jumps", 5, 40)
    assert np.load(out / "a_person_jumps.npy").shape == (40, 22, 3)

    missing = _run_main_job([], tmp_path / "no-bundle", tmp_path / "none", cwd=tmp_path)
    assert missing.returncode == 2
    assert "$LAMP_BUNDLE" in missing.stderr and "manifest.json" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1 and not (tmp_path / "none").exists()


@pytest.mark.skipif(not (REPO / ".venv" / ".lamp-installed").is_file(), reason="no set-up .venv in this checkout")
def test_the_lamp_script_reaches_the_main_job(tmp_path):
    completed = subprocess.run(
        [str(REPO / "lamp"), "--help"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"},
    )
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert completed.stdout.startswith("usage: ./lamp") and "--seed" in completed.stdout
