"""Headless text to motion into a .blend (and BVH / FBX):

    blender -b --python-exit-code 1 --python lamp_blender/batch.py -- --prompt "a person walks" --out walk.blend
    python -m lamp_blender.batch --prompt "a person walks" --seconds 4 --samples 2 --out walk.blend --bvh out/
    python -m lamp_blender.batch --prompt "a person waves" --out wave.blend --joints wave.npy --caption \
        --summary wave.json

Starts its own backend (`<checkout>/.venv/bin/python -m backend serve`, or $LAMP_BACKEND_PYTHON), makes
one SMPL-style armature and one action per prompt and sample (the first assigned, scene at 20 fps;
the backend fits each motion onto its skeleton and locks its planted feet unless --no-foot-lock, and
the action's "lamp_foot_lock" says which),
with --caption asks the backend to describe each generated motion (custom property "lamp_caption"),
saves the file, stops the backend. Besides the .blend: BVH / FBX of each action, the generated joints
(.npy, float32 (T, 22, 3), Y-up metres, before retargeting) and a JSON summary. Progress goes to
stdout; exit code 0 on success, 2 for bad arguments, 1 for any other failure (one line on stderr).
Runs in the bpy module and in Blender 3.4+ (Debian's; there with the add-on code loaded from this
checkout, numpy from python3-numpy).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import secrets
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

MAX_SECONDS = 9.8
MAX_SAMPLES = 16


class BatchError(Exception):
    """A failure reported as one line (exit code 1)."""


class UsageError(Exception):
    """Bad arguments (one line, exit code 2)."""


@dataclass
class GeneratedMotion:
    """One generated sample and what became of it: its action, caption and the files written for it."""

    action: object  # bpy.types.Action
    prompt: str
    seed: int
    fps: float
    joints: object  # ndarray (T, 22, 3) float64, as the backend sent it (before retargeting)
    caption: str | None = None
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return int(len(self.joints))

    def summary(self) -> dict:
        return {"name": self.action.name, "prompt": self.prompt, "seed": self.seed, "frames": self.frames,
                "fps": self.fps, "caption": self.caption,
                "files": {k: str(Path(v).absolute()) for k, v in self.files.items()}}


def _argv(argv: list[str] | None) -> list[str]:
    """Arguments after Blender's `--` (blender -b --python batch.py -- ...), else all of them."""
    if argv is not None:
        return argv
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="blender -b --python lamp_blender/batch.py --  (or: python -m lamp_blender.batch)",
        description="Generate motion from text with the LaMP backend and save it as actions in a .blend file.")
    parser.add_argument("--prompt", action="append", default=[], help="the motion to make (may be repeated)")
    parser.add_argument("--prompts", type=Path, help="a text file with one prompt per line (# starts a comment)")
    parser.add_argument("--seconds", type=float, help=f"length of each motion, at most {MAX_SECONDS} "
                                                      "(default: the bundle's length estimate per prompt)")
    parser.add_argument("--samples", type=int, default=1, help=f"motions per prompt (1 to {MAX_SAMPLES}; default 1)")
    parser.add_argument("--rank", action="store_true",
                        help="with several samples, the one LaMP matches best to the prompt comes first (and is "
                             "the armature's action)")
    parser.add_argument("--seed", type=int, default=0, help="seed of each prompt's first sample (default 0)")
    parser.add_argument("--no-foot-lock", action="store_true",
                        help="leave the feet as generated (default: planted feet are pinned where they landed; the "
                             "action's 'lamp_foot_lock' records which)")
    parser.add_argument("--bundle", type=Path, help="model bundle folder (default: the backend's models/default)")
    parser.add_argument("--out", type=Path, required=True, help="the .blend file to write")
    parser.add_argument("--bvh", type=Path, help="also write BVH: a file (one action) or a folder (one file per action)")
    parser.add_argument("--fbx", type=Path, help="also write FBX: a file (one action) or a folder (one file per action)")
    parser.add_argument("--joints", type=Path, help="also write the generated joints as .npy (float32 (T, 22, 3), "
                                                    "Y-up metres, before retargeting): a file (one action) or a folder")
    parser.add_argument("--caption", action="store_true",
                        help="ask the backend to caption each generated motion (stored as the action's 'lamp_caption'; "
                             "none where the bundle has no captioning stage)")
    parser.add_argument("--summary", type=Path,
                        help="also write a JSON summary: {prompt, seed, frames, fps, caption, files} of the first "
                             "action, and the same for each under 'actions'")
    return parser


def read_prompts(args) -> list[str]:
    prompts = [p.strip() for p in args.prompt]
    if args.prompts is not None:
        try:
            lines = args.prompts.read_text(encoding="utf-8").splitlines()
        except OSError as error:
            raise UsageError(f"--prompts {args.prompts}: {error.strerror or error}") from None
        prompts += [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]
    if not prompts and args.prompts is not None:
        raise UsageError(f"--prompts {args.prompts}: no prompt in it (one a line; # starts a comment)")
    if not prompts:
        # Deliberately no default prompt (./lamp has one): a batch without prompts is a mistake.
        raise UsageError('no prompt: give --prompt "a person walks" (may be repeated) or --prompts FILE (one a line)')
    if any(not p for p in prompts):
        raise UsageError("--prompt: a prompt is empty")
    return prompts


def check_arguments(args) -> None:
    if args.seconds is not None and not 0 < args.seconds <= MAX_SECONDS:
        raise UsageError(f"--seconds must be in (0, {MAX_SECONDS}]; got {args.seconds:g}")
    if not 1 <= args.samples <= MAX_SAMPLES:
        raise UsageError(f"--samples must be 1 to {MAX_SAMPLES}; got {args.samples}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0; got {args.seed}")
    if args.out.suffix.lower() != ".blend":
        raise UsageError(f"--out must name a .blend file; got {args.out}")
    if args.bundle is not None and not args.bundle.is_dir():
        raise UsageError(f"--bundle {args.bundle}: no such folder")
    if args.summary is not None and args.summary.suffix.lower() != ".json":
        raise UsageError(f"--summary must name a .json file; got {args.summary}")
    if args.joints is not None and not args.joints.is_dir() and args.joints.suffix not in ("", ".npy"):
        raise UsageError(f"--joints must name a .npy file or a folder; got {args.joints}")
    for flag, path in (("--out", args.out), ("--bvh", args.bvh), ("--fbx", args.fbx), ("--joints", args.joints),
                       ("--summary", args.summary)):
        if path is not None:
            folder = path if path.is_dir() or not path.suffix else path.parent
            if not folder.absolute().parent.is_dir() and not folder.is_dir():
                raise UsageError(f"{flag} {path}: the folder {folder} does not exist")


def _package() -> str:
    """The package this file belongs to; as a Blender --python script, the checkout is put on sys.path."""
    if __package__:
        return __package__
    checkout = Path(__file__).resolve().parents[1]
    if str(checkout) not in sys.path:
        sys.path.insert(0, str(checkout))
    return "lamp_blender"


def _module(name: str):
    return importlib.import_module(f"{_package()}.{name}")


def _say(message: str) -> None:
    print(f"lamp batch: {message}", flush=True)


def export_paths(target: Path, names: list[str], suffix: str) -> list[Path]:
    """One file per action: into the folder `target`, or `target` itself for a single action
    (several actions and a file name: <stem>_<i><suffix> beside it)."""
    safe = [_file_name(n) for n in names]
    if target.is_dir() or not target.suffix:
        return [target / f"{n}{suffix}" for n in safe]
    if len(names) == 1:
        return [target]
    return [target.with_name(f"{target.stem}_{i}{target.suffix}") for i in range(len(names))]


def _file_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip("._") or "action"


def _atomic_export(path: Path, write) -> None:
    """write(temp_path) into a temporary file beside `path`, then rename it into place. The temporary
    name is not created beforehand: Blender would keep a .blend1 backup of an existing (empty) file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}{path.suffix}")
    try:
        write(str(temp))
        if not temp.is_file():
            raise BatchError(f"Blender wrote nothing to {path}")
        os.replace(temp, path)
    finally:
        for leftover in (temp, temp.with_name(temp.name + "1")):
            if leftover.exists():
                leftover.unlink()


def _ensure_addon(bpy, module: str) -> None:
    import addon_utils

    if module not in bpy.context.preferences.addons:
        addon_utils.enable(module, default_set=True)


def export_actions(bpy, obj, generated: list[GeneratedMotion], bvh: Path | None, fbx: Path | None) -> None:
    """BVH / FBX files of each generated motion's action (recorded in its `files`)."""
    action_compat = _module("action_compat")
    scene = bpy.context.scene
    for flag, target, suffix in (("bvh", bvh, ".bvh"), ("fbx", fbx, ".fbx")):
        if target is None:
            continue
        _ensure_addon(bpy, "io_anim_bvh" if flag == "bvh" else "io_scene_fbx")
        for motion, path in zip(generated, export_paths(target, [m.action.name for m in generated], suffix)):
            action = motion.action
            action_compat.assign(obj, action)
            first, last = (int(round(f)) for f in action.frame_range)
            scene.frame_start, scene.frame_end = first, last
            for other in bpy.context.view_layer.objects:
                other.select_set(other == obj)
            bpy.context.view_layer.objects.active = obj
            if flag == "bvh":
                _atomic_export(path, lambda p: bpy.ops.export_anim.bvh(
                    filepath=p, frame_start=first, frame_end=last, rotate_mode="NATIVE", root_transform_only=True))
            else:
                _atomic_export(path, lambda p: bpy.ops.export_scene.fbx(
                    filepath=p, use_selection=True, object_types={"ARMATURE"}, add_leaf_bones=False,
                    bake_anim=True, bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False))
            motion.files[flag] = path
            _say(f"wrote {path}")
    action_compat.assign(obj, generated[0].action)


def write_joints(generated: list[GeneratedMotion], target: Path) -> None:
    """Each motion's joints as generated, float32 (T, 22, 3), into .npy files (recorded in `files`)."""
    import numpy as np

    for motion, path in zip(generated, export_paths(target, [m.action.name for m in generated], ".npy")):
        joints = np.ascontiguousarray(motion.joints, dtype=np.float32)
        _atomic_export(path, lambda p: np.save(p, joints, allow_pickle=False))
        motion.files["joints"] = path
        _say(f"wrote {path}")


def caption_motions(process, generated: list[GeneratedMotion]) -> None:
    """The backend's caption of each motion, on the motion and as its action's "lamp_caption". A
    bundle without a captioning stage leaves every caption None; any other failure is a BatchError."""
    client = _module("client")
    for number, motion in enumerate(generated, 1):
        try:
            answer = process.call(lambda c: c.caption(motion.joints))
        except client.CaptioningUnavailable as error:
            _say(f"no captions: {error}")
            return
        except client.BackendError as error:
            raise BatchError(f"captioning '{motion.action.name}': {error}") from None
        captions = answer.get("captions") if isinstance(answer, dict) else None
        if not captions or not isinstance(captions[0], str):
            raise BatchError(f"captioning '{motion.action.name}': the backend answered without a caption")
        motion.caption = captions[0]
        motion.action["lamp_caption"] = motion.caption
        _say(f"[{number}/{len(generated)}] caption of {motion.action.name!r}: {motion.caption}")


def summary(generated: list[GeneratedMotion], blend: Path) -> dict:
    """{prompt, seed, frames, fps, caption, files} of the first (assigned) motion, files with the .blend,
    and the same for every motion under "actions"."""
    first = generated[0].summary()
    first.pop("name")
    first["files"] = {"blend": str(blend.absolute()), **first["files"]}
    return {**first, "actions": [m.summary() for m in generated]}


def write_summary(path: Path, content: dict) -> None:
    text = json.dumps(content, indent=2, ensure_ascii=False) + "\n"
    _atomic_export(path, lambda p: Path(p).write_text(text, encoding="utf-8"))
    _say(f"wrote {path}")


def save_blend(bpy, path: Path) -> None:
    """Save a copy of the file as `path` atomically (a temporary file beside it, then a rename)."""
    _atomic_export(path, lambda p: bpy.ops.wm.save_as_mainfile(filepath=p, copy=True))


def run(args) -> int:
    prompts = read_prompts(args)
    check_arguments(args)
    started = time.monotonic()
    backend_process = _module("backend_process")
    jobs = _module("jobs")
    session = _module("session")
    config = session.default_config()
    python = os.environ.get("LAMP_BACKEND_PYTHON") or config.python
    if not python:
        raise BatchError(f"no backend interpreter: {session.PACKAGE_ROOT.parent}/.venv/bin/python is missing "
                         "(run ./run_tests or scripts/setup_env.sh once) or set LAMP_BACKEND_PYTHON")
    config = backend_process.BackendConfig(python=python, bundle=str(args.bundle.absolute()) if args.bundle else "",
                                           library_root=config.library_root)
    process = backend_process.BackendProcess(config, restarts=0)
    _say("starting the backend")
    # the backend loads its models while Blender's side imports: both take seconds
    start = jobs.Job(lambda job: process.start(), "start").start()
    try:
        import bpy

        motions = _module("motions")
        rig = _module("rig")
        if start.wait() is not jobs.JobState.DONE:
            raise BatchError(str(start.error))
        _say(f"backend ready in {time.monotonic() - started:.1f} s (pid {process.pid})")
        bpy.ops.wm.read_homefile(use_empty=True)
        obj = rig.create_smpl_armature(bpy.context)
        generated: list[GeneratedMotion] = []
        for number, prompt in enumerate(prompts, 1):
            _say(f"[{number}/{len(prompts)}] generating {args.samples} x '{prompt}'")
            answer = process.call(lambda client: client.generate(
                prompt, seconds=args.seconds, seed=args.seed, samples=args.samples, rank=args.rank,
                foot_lock=not args.no_foot_lock))
            samples = motions.sample_joints(answer)
            settings = {"seconds": args.seconds, "guidance": answer.get("guidance"),
                        "iterations": answer.get("iterations"), "samples": args.samples,
                        "foot_lock": bool(answer.get("foot_lock", not args.no_foot_lock))}
            _, made = motions.apply_samples(bpy.context, obj, samples, prompt, settings)
            fps = float(answer.get("fps") or _module("skeleton_data").FPS)
            generated += [GeneratedMotion(action, prompt, seed, fps, joints)
                          for action, (seed, joints) in zip(made, samples)]
            _say(f"[{number}/{len(prompts)}] {', '.join(f'{a.name!r}' for a in made)}: {len(samples[0][1])} frames")
        if args.caption:
            caption_motions(process, generated)
        _module("action_compat").assign(obj, generated[0].action)
        rig.set_scene_rate(bpy.context.scene, max(m.frames for m in generated))
        export_actions(bpy, obj, generated, args.bvh, args.fbx)
        if args.joints is not None:
            write_joints(generated, args.joints)
        rig.set_scene_rate(bpy.context.scene, generated[0].frames)
        save_blend(bpy, args.out)
        _say(f"wrote {args.out} ({len(generated)} action(s), scene at 20 fps) in {time.monotonic() - started:.1f} s")
        if args.summary is not None:
            write_summary(args.summary, summary(generated, args.out))
    finally:
        start.wait()
        process.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(_argv(argv))
    except SystemExit as exit_:
        return int(exit_.code or 0)
    try:
        return run(args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr, flush=True)
        return 2
    except Exception as error:  # noqa: BLE001 - one line for the user, whatever went wrong
        message = str(error) or type(error).__name__
        print(f"error: {message}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    code = main()
    if code:
        sys.exit(code)
