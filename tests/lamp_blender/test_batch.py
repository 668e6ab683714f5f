"""The headless batch script, run as users run it: `python -m lamp_blender.headless.batch` (bpy module) and
`blender -b --python lamp_blender/headless/batch.py --` through Debian's real Blender binary (3.4: the legacy
path, no extension system), each starting and stopping its own backend with a tiny bundle."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lamp_blender.headless import batch

pytest.importorskip("torch", reason="the backend needs torch")

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "LAMP_BACKEND_PYTHON": sys.executable}


def _run(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(command, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=300)


def _bvh_frames(path: Path) -> int:
    for line in path.read_text().splitlines():
        if line.startswith("Frames:"):
            return int(line.split()[1])
    raise AssertionError(f"{path} has no Frames: line")


def _read_blend(bpy, path: Path) -> dict:
    bpy.ops.wm.open_mainfile(filepath=str(path))
    try:
        scene = bpy.context.scene
        return {
            "actions": {
                a.name: (a.use_fake_user, a.get("lamp_prompt"), a.get("lamp_seed"), a.get("lamp_frames"))
                for a in bpy.data.actions
            },
            "foot_lock": {a.name: a.get("lamp_foot_lock") for a in bpy.data.actions},
            "armatures": [o.name for o in bpy.data.objects if o.type == "ARMATURE"],
            "fps": scene.render.fps,
            "active": [
                o.animation_data.action.name for o in bpy.data.objects if o.animation_data and o.animation_data.action
            ],
        }
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)


def test_batch_in_the_bpy_module_writes_blend_and_bvh(bpy, tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("# one per line\na person jumps\n\n")
    out = tmp_path / "out" / "walk.blend"
    out.parent.mkdir()
    summary_file = tmp_path / "summary.json"
    completed = _run(
        [
            sys.executable,
            "-m",
            "lamp_blender.headless.batch",
            "--prompt",
            "a person walks",
            "--prompts",
            str(prompts),
            "--seconds",
            "1.6",
            "--samples",
            "2",
            "--seed",
            "7",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--bvh",
            str(tmp_path / "bvh"),
            "--joints",
            str(tmp_path / "joints"),
            "--caption",
            "--summary",
            str(summary_file),
        ],
        REPO,
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    assert "[2/2]" in completed.stdout and "wrote" in completed.stdout.splitlines()[-1]
    assert "no captions: this bundle has no captioning stage" in completed.stdout
    content = _read_blend(bpy, out)
    assert content["actions"] == {
        "a person walks #7": (True, "a person walks", 7, 32),
        "a person walks #8": (True, "a person walks", 8, 32),
        "a person jumps #7": (True, "a person jumps", 7, 32),
        "a person jumps #8": (True, "a person jumps", 8, 32),
    }
    assert content["armatures"] == ["LaMP_SMPL"] and content["fps"] == 20
    assert content["active"] == ["a person walks #7"]
    assert set(content["foot_lock"].values()) == {True}  # (a bool in Blender 5, an int 1 in older ones)
    bvh_files = sorted((tmp_path / "bvh").iterdir())
    assert [p.name for p in bvh_files] == [
        "a_person_jumps__7.bvh",
        "a_person_jumps__8.bvh",
        "a_person_walks__7.bvh",
        "a_person_walks__8.bvh",
    ]
    assert all(_bvh_frames(p) == 32 for p in bvh_files)
    assert sorted(p.name for p in out.parent.iterdir()) == ["walk.blend"]  # no temporary files left

    joints = {p.stem: np.load(p) for p in sorted((tmp_path / "joints").iterdir())}
    assert sorted(joints) == [p.stem for p in bvh_files]
    assert all(j.dtype == np.float32 and j.shape == (32, 22, 3) for j in joints.values())
    assert not np.allclose(joints["a_person_walks__7"], joints["a_person_walks__8"])  # each sample its own motion
    summary = json.loads(summary_file.read_text())
    assert {k: summary[k] for k in ("prompt", "seed", "frames", "fps", "caption")} == {
        "prompt": "a person walks",
        "seed": 7,
        "frames": 32,
        "fps": 20.0,
        "caption": None,
    }
    assert summary["files"] == {
        "blend": str(out),
        "bvh": str(tmp_path / "bvh" / "a_person_walks__7.bvh"),
        "joints": str(tmp_path / "joints" / "a_person_walks__7.npy"),
    }
    assert [(a["name"], a["seed"], a["caption"]) for a in summary["actions"]] == [
        ("a person walks #7", 7, None),
        ("a person walks #8", 8, None),
        ("a person jumps #7", 7, None),
        ("a person jumps #8", 8, None),
    ]
    assert all(Path(path).is_file() for a in summary["actions"] for path in a["files"].values())


def test_a_ranked_batch_makes_the_best_match_the_armatures_action(bpy, tiny_backend_files, tmp_path):
    from backend.service.engine import Engine

    bundle, _ = tiny_backend_files
    out = tmp_path / "ranked.blend"
    completed = _run(
        [
            sys.executable,
            "-m",
            "lamp_blender.headless.batch",
            "--prompt",
            "a person walks",
            "--seconds",
            "1.6",
            "--samples",
            "3",
            "--seed",
            "7",
            "--rank",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
        ],
        REPO,
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    ranked = Engine(bundle, device="cpu", batching=False).generate(
        "a person walks", seconds=1.6, seed=7, samples=3, rank=True
    )[0]
    content = _read_blend(bpy, out)
    assert sorted(content["actions"]) == ["a person walks #7", "a person walks #8", "a person walks #9"]
    assert content["active"] == [f"a person walks #{ranked.samples[0].seed}"]


def test_no_foot_lock_keeps_the_fitted_feet_and_says_so_on_the_actions(bpy, tiny_backend_files, tmp_path):
    from backend.service.engine import Engine

    bundle, _ = tiny_backend_files
    out = tmp_path / "sliding.blend"
    completed = _run(
        [
            sys.executable,
            "-m",
            "lamp_blender.headless.batch",
            "--prompt",
            "a person walks",
            "--seconds",
            "1.6",
            "--samples",
            "2",
            "--seed",
            "3",
            "--no-foot-lock",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--joints",
            str(tmp_path / "joints"),
        ],
        REPO,
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    content = _read_blend(bpy, out)
    assert content["foot_lock"] == {"a person walks #3": False, "a person walks #4": False}
    expected = Engine(bundle, device="cpu", batching=False).generate(
        "a person walks", seconds=1.6, seed=3, samples=2, foot_lock=False
    )[0]
    for sample in expected.samples:
        np.testing.assert_allclose(
            np.load(tmp_path / "joints" / f"a_person_walks__{sample.seed}.npy"), sample.joints, atol=1e-5
        )
    assert "--no-foot-lock" in batch.build_parser().format_help()


@pytest.mark.skipif(shutil.which("blender") is None, reason="no blender binary (apt-get install blender python3-numpy)")
def test_batch_through_the_blender_binary(bpy, tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    out = tmp_path / "jump.blend"
    completed = _run(
        [
            "blender",
            "-b",
            "--factory-startup",
            "--python-exit-code",
            "1",
            "--python",
            str(REPO / "lamp_blender" / "headless" / "batch.py"),
            "--",
            "--prompt",
            "a person jumps high",
            "--seconds",
            "2",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--fbx",
            str(tmp_path / "jump.fbx"),
            "--joints",
            str(tmp_path / "jump.npy"),
            "--caption",
            "--summary",
            str(tmp_path / "jump.json"),
        ],
        tmp_path,
    )
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-2000:]
    assert (tmp_path / "jump.fbx").stat().st_size > 0
    assert np.load(tmp_path / "jump.npy").shape == (40, 22, 3)
    summary = json.loads((tmp_path / "jump.json").read_text())
    assert (summary["prompt"], summary["frames"], summary["caption"]) == ("a person jumps high", 40, None)
    assert sorted(summary["files"]) == ["blend", "fbx", "joints"]
    content = _read_blend(bpy, out)  # a Blender 3.4 file, read by bpy 5
    assert content["actions"] == {"a person jumps high": (True, "a person jumps high", 0, 40)}
    assert content["fps"] == 20 and content["armatures"] == ["LaMP_SMPL"]


def test_bad_arguments_exit_2_with_one_line(tmp_path):
    cases = [
        (["--out", str(tmp_path / "x.blend")], 'give --prompt "a person walks"'),
        (["--prompt", "walk", "--seconds", "12", "--out", str(tmp_path / "x.blend")], "--seconds must be"),
        (["--prompt", "walk", "--out", str(tmp_path / "x.txt")], "must name a .blend"),
        (["--prompt", "walk", "--samples", "0", "--out", str(tmp_path / "x.blend")], "--samples must be"),
        (["--prompts", str(tmp_path / "none.txt"), "--out", str(tmp_path / "x.blend")], "none.txt"),
        (
            ["--prompt", "walk", "--summary", str(tmp_path / "s.txt"), "--out", str(tmp_path / "x.blend")],
            "--summary must",
        ),
        (
            ["--prompt", "walk", "--joints", str(tmp_path / "j.txt"), "--out", str(tmp_path / "x.blend")],
            "--joints must",
        ),
        # missing folders are made (test_batch_output), but not inside a file
        (
            [
                "--prompt",
                "walk",
                "--joints",
                str(REPO / "README.md" / "such" / "j.npy"),
                "--out",
                str(tmp_path / "x.blend"),
            ],
            "README.md is a file, not a folder",
        ),
    ]
    for arguments, message in cases:
        completed = _run([sys.executable, "-m", "lamp_blender.headless.batch", *arguments], REPO)
        assert completed.returncode == 2, (arguments, completed.stderr)
        assert message in completed.stderr and len(completed.stderr.strip().splitlines()) == 1, completed.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_prompts_file_without_prompts_says_so(tmp_path):
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("# only a comment\n\n   \n", encoding="utf-8")
    args = batch.build_parser().parse_args(["--prompts", str(prompts), "--out", str(tmp_path / "x.blend")])
    with pytest.raises(batch.UsageError, match="prompts.txt: no prompt in it"):
        batch.read_prompts(args)


def test_a_backend_failure_exits_1_and_writes_nothing(tmp_path):
    not_a_bundle = tmp_path / "empty"
    not_a_bundle.mkdir()
    completed = _run(
        [
            sys.executable,
            "-m",
            "lamp_blender.headless.batch",
            "--prompt",
            "walk",
            "--bundle",
            str(not_a_bundle),
            "--out",
            str(tmp_path / "x.blend"),
        ],
        REPO,
    )
    assert completed.returncode == 1
    assert "could not load its models" in completed.stderr and "manifest.json" in completed.stderr
    assert not (tmp_path / "x.blend").exists()


class _Answering:
    """A backend process manager whose client answers /v1/caption with `answer` (or raises it)."""

    def __init__(self, answer):
        self.answer, self.requests = answer, []

    def call(self, request):
        return request(self)

    def caption(self, joints):
        self.requests.append(np.asarray(joints).shape)
        if isinstance(self.answer, Exception):
            raise self.answer
        return self.answer


def _generated(bpy, count: int):
    from lamp_blender.headless.batch import GeneratedMotion

    rng = np.random.default_rng(0)
    return [
        GeneratedMotion(bpy.data.actions.new(f"motion {i}"), "a person waves", i, 20.0, rng.normal(size=(8, 22, 3)))
        for i in range(count)
    ]


def test_captions_go_onto_the_actions_and_into_the_summary(bpy):
    from lamp_blender.headless.batch import caption_motions, summary

    generated = _generated(bpy, 2)
    backend = _Answering({"captions": ["a person waves the right hand"]})
    caption_motions(backend, generated)
    assert backend.requests == [(8, 22, 3), (8, 22, 3)]
    assert [m.action["lamp_caption"] for m in generated] == ["a person waves the right hand"] * 2
    content = summary(generated, Path("x.blend"))
    assert content["caption"] == "a person waves the right hand" and content["frames"] == 8
    assert [a["caption"] for a in content["actions"]] == ["a person waves the right hand"] * 2


def test_caption_failures(bpy):
    from lamp_blender.client import NO_CAPTIONING, BackendError, CaptioningUnavailable
    from lamp_blender.headless.batch import BatchError, caption_motions

    generated = _generated(bpy, 2)
    unavailable = _Answering(CaptioningUnavailable(NO_CAPTIONING, 409))
    caption_motions(unavailable, generated)  # a bundle without m2t: no captions, asked once, no error
    assert unavailable.requests == [(8, 22, 3)] and all(m.caption is None for m in generated)
    assert all("lamp_caption" not in m.action.keys() for m in generated)
    with pytest.raises(BatchError, match="captioning 'motion 0'.*failed"):
        caption_motions(_Answering(BackendError("backend /caption failed (500): boom", 500)), generated)
    with pytest.raises(BatchError, match="without a caption"):
        caption_motions(_Answering({"captions": []}), generated)
