"""Headless text to motion into a .blend (and BVH / FBX):

    blender -b --python-exit-code 1 --python lamp_blender/headless/batch.py -- --prompt "a person walks" \
        --out walk.blend
    python -m lamp_blender.headless.batch --prompt "a person walks" --seconds 4 --samples 2 --out walk.blend --bvh out/
    python -m lamp_blender.headless.batch --prompt "a person waves" --out wave.blend --joints wave.npy --caption \
        --summary wave.json
    python -m lamp_blender.headless.batch --sequence shot.txt --out shot.blend --bvh shot.bvh  # seconds<TAB>prompt
    python -m lamp_blender.headless.batch --prompt "a person walks" --path s.txt --out walk.blend  # x y [z], Z up

Starts its own backend (`<checkout>/.venv/bin/python -m backend serve`, or $LAMP_BACKEND_PYTHON), makes
one SMPL-style armature and one action per prompt and sample (the first assigned, scene at 20 fps;
the backend fits each motion onto its skeleton and locks its planted feet unless --no-foot-lock, and
the action's "lamp_foot_lock" says which),
with --sequence FILE one action of the file's prompts in order instead (the backend's sequence: each
segment's prompt, start frame and seconds in "lamp_segment_prompts", "lamp_segment_starts" and
"lamp_segment_seconds"),
with --path FILE one action of the one --prompt's locomotion along the file's polyline (in Blender's
frame: one `x y` or `x y z` a line, metres, Z up, from the armature at the origin; the backend's
/v1/path: "lamp_path_length", "lamp_path_speed", ... on the action),
a --seconds longer than a counted prompt's estimated length holds its count (the backend's count
hold: "lamp_count_held" and "lamp_count_hold" on the action, "count_hold" in the summary),
with --caption asks the backend to describe each generated motion (custom property "lamp_caption"),
records LaMP's match of each motion to its prompt ("lamp_match") and warns, on stdout and in the
summary, about those below the bundle's calibrated threshold (the model may not know the motion),
saves the file, stops the backend. Besides the .blend: BVH / FBX of each action, the generated joints
(.npy, float32 (T, 22, 3), Y-up metres, before retargeting) and a JSON summary. Progress goes to
stdout; exit code 0 on success, 2 for bad arguments, 1 for any other failure (one line on stderr).
Runs in the bpy module and in Blender 3.4+ (Debian's; there with the add-on code loaded from this
checkout, numpy from python3-numpy).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import secrets
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path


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
    match: float | None = None  # LaMP's match of the motion to its prompt, as the backend sent it
    match_threshold: float | None = None  # the bundle's calibrated threshold (None: not calibrated)
    segments: list[dict] | None = None  # a --sequence motion's segments: prompt, seconds, start_frame, frames
    count_hold: dict | None = None  # the backend's count hold: {held, reason, estimated_seconds, ...}
    path: dict | None = None  # a --path motion's: {file, path_length, speed, seconds, reached_end}

    @property
    def frames(self) -> int:
        return int(len(self.joints))

    @property
    def low_match(self) -> bool:
        """Whether the match is below the bundle's threshold: the model may not know this motion."""
        return self.match is not None and self.match_threshold is not None and self.match < self.match_threshold

    def summary(self) -> dict:
        return {
            "name": self.action.name,
            "prompt": self.prompt,
            "seed": self.seed,
            "frames": self.frames,
            "fps": self.fps,
            "caption": self.caption,
            "match": self.match,
            "match_threshold": self.match_threshold,
            "low_match": self.low_match,
            **({"segments": self.segments} if self.segments is not None else {}),
            **({"count_hold": self.count_hold} if self.count_hold is not None else {}),
            **({"path": self.path} if self.path is not None else {}),
            "files": {k: str(Path(v).absolute()) for k, v in self.files.items()},
        }


def _argv(argv: list[str] | None) -> list[str]:
    """Arguments after Blender's `--` (blender -b --python batch.py -- ...), else all of them."""
    if argv is not None:
        return argv
    return sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]


def build_parser() -> argparse.ArgumentParser:
    limits = _module("limits")
    parser = argparse.ArgumentParser(
        prog="blender -b --python lamp_blender/headless/batch.py --  (or: python -m lamp_blender.headless.batch)",
        description="Generate motion from text with the LaMP backend and save it as actions in a .blend file.",
    )
    parser.add_argument("--prompt", action="append", default=[], help="the motion to make (may be repeated)")
    parser.add_argument("--prompts", type=Path, help="a text file with one prompt per line (# starts a comment)")
    parser.add_argument(
        "--sequence",
        type=Path,
        help="instead of prompts: a text file of one `seconds<TAB>prompt` a line (# starts a "
        f"comment), made into ONE continuous action of those prompts in order (up to {limits.MAX_SEGMENTS} "
        f"segments, {limits.MAX_TOTAL_SECONDS:g} s in all)",
    )
    parser.add_argument(
        "--path",
        type=Path,
        help='with one --prompt (the locomotion: "a person walks"): a text file of one `x y` or '
        "`x y z` a line (metres, Blender's frame: Z up; # starts a comment), the polyline the "
        "motion follows from its first point: ONE action as long as the path needs",
    )
    parser.add_argument(
        "--seconds",
        type=float,
        help=f"length of each motion, at most {limits.MAX_SECONDS:g} "
        "(default: the bundle's length estimate per prompt); longer "
        "than that estimate, a count or an end in the prompt is held "
        "(made at the estimate, then its end state)",
    )
    parser.add_argument(
        "--samples", type=int, default=1, help=f"motions per prompt (1 to {limits.MAX_SAMPLES}; default 1)"
    )
    parser.add_argument(
        "--rank",
        action="store_true",
        help="with several samples, the one LaMP matches best to the prompt comes first (and is the armature's action)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of each prompt's first sample (default 0)")
    parser.add_argument(
        "--no-foot-lock",
        action="store_true",
        help="leave the feet as generated (default: planted feet are pinned where they landed; the "
        "action's 'lamp_foot_lock' records which)",
    )
    parser.add_argument("--bundle", type=Path, help="model bundle folder (default: the backend's models/default)")
    parser.add_argument("--out", type=Path, required=True, help="the .blend file to write")
    parser.add_argument(
        "--bvh", type=Path, help="also write BVH: a file (one action) or a folder (one file per action)"
    )
    parser.add_argument(
        "--fbx", type=Path, help="also write FBX: a file (one action) or a folder (one file per action)"
    )
    parser.add_argument(
        "--joints",
        type=Path,
        help="also write the generated joints as .npy (float32 (T, 22, 3), "
        "Y-up metres, before retargeting): a file (one action) or a folder",
    )
    parser.add_argument(
        "--caption",
        action="store_true",
        help="ask the backend to caption each generated motion (stored as the action's 'lamp_caption'; "
        "none where the bundle has no captioning stage)",
    )
    parser.add_argument(
        "--summary",
        type=Path,
        help="also write a JSON summary: {prompt, seed, frames, fps, caption, match, "
        "match_threshold, low_match, files} of the first action, the same for each under "
        "'actions', and 'warnings' for the actions whose LaMP match is below the bundle's "
        "calibrated threshold (the model may not know the motion)",
    )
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


def read_sequence(args):
    """The --sequence file's segments (None without --sequence), checked; UsageError naming the line
    or the option that does not go with it."""
    if args.sequence is None:
        return None
    for option, given in (
        ("--prompt", bool(args.prompt)),
        ("--prompts", args.prompts is not None),
        ("--seconds", args.seconds is not None),
        ("--samples", args.samples != 1),
        ("--rank", args.rank),
        ("--caption", args.caption),
    ):
        if given:
            raise UsageError(
                f"{option} does not go with --sequence: the file gives the prompts and their seconds, "
                "and a sequence is one motion (longer than a caption describes)"
            )
    try:
        text = args.sequence.read_text(encoding="utf-8")
    except OSError as error:
        raise UsageError(f"--sequence {args.sequence}: {error.strerror or error}") from None
    except UnicodeDecodeError as error:
        raise UsageError(f"--sequence {args.sequence}: not UTF-8 text ({error.reason})") from None
    try:
        return _module("sequence_motion").read_sequence_text(text)
    except ValueError as error:
        raise UsageError(f"--sequence {args.sequence}: {error}") from None


def generate_sequence_action(bpy, process, obj, segments, args) -> GeneratedMotion:
    """The --sequence file's segments as one action on `obj` (from frame 1), progress per segment."""
    sequence_motion = _module("sequence_motion")
    total, seen = len(segments), [-1]

    def progress(state: dict) -> None:
        done = int(state.get("done") or 0)
        if done != seen[0]:
            seen[0] = done
            _say(f"[sequence] {done} of {total} segment(s) made")

    _say(f"[sequence] generating {total} segment(s), {sum(s.seconds for s in segments):g} s")
    pairs, limits = [(s.prompt, s.seconds) for s in segments], _module("limits")
    limits.check_served(process.served_limits, limits.sequence_asked(pairs, {}))
    answer = process.call(
        lambda client: client.sequence(
            pairs,
            seed=args.seed,
            foot_lock=not args.no_foot_lock,
            progress=progress,
        )
    )
    if answer is None:
        raise BatchError("the backend's sequence was cancelled")
    settings = {
        "guidance": answer.get("guidance"),
        "iterations": answer.get("iterations"),
        "foot_lock": bool(answer.get("foot_lock", not args.no_foot_lock)),
        "sequence_source": "file",
    }
    _, action = sequence_motion.apply_sequence(bpy.context, obj, answer, 1, settings, keep_scene_range=False)
    seed, joints, spans = sequence_motion.answer_motion(answer)
    _say(f"[sequence] '{action.name}': {len(joints)} frames")
    return GeneratedMotion(
        action,
        str(action["lamp_prompt"]),
        seed,
        float(answer.get("fps") or 20.0),
        joints,
        segments=[
            {
                "prompt": span["text"],
                "seconds": span["seconds"],
                "start_frame": 1 + int(span["start"]),
                "frames": int(span["end"]) - int(span["start"]),
            }
            for span in spans
        ],
    )


def read_path(args):
    """The --path file's points (None without --path): (N, 3) in Blender's frame, Z up; UsageError
    naming the line or the option that does not go with it."""
    if args.path is None:
        return None
    for option, given in (
        ("--sequence", args.sequence is not None),
        ("--prompts", args.prompts is not None),
        ("--seconds", args.seconds is not None),
        ("--samples", args.samples != 1),
        ("--rank", args.rank),
        ("--caption", args.caption),
    ):
        if given:
            raise UsageError(
                f"{option} does not go with --path: the path's length and the prompt's speed give the "
                "motion's length, and a path is one motion (longer than a caption describes)"
            )
    if len(args.prompt) != 1 or not args.prompt[0].strip():
        raise UsageError('--path needs exactly one --prompt: the locomotion ("a person walks")')
    try:
        text = args.path.read_text(encoding="utf-8")
    except OSError as error:
        raise UsageError(f"--path {args.path}: {error.strerror or error}") from None
    except UnicodeDecodeError as error:
        raise UsageError(f"--path {args.path}: not UTF-8 text ({error.reason})") from None
    try:
        points = _module("path_motion").read_path_text(text)
        _module("path_motion").checked_path(points, (0.0, 0.0, 0.0))
    except ValueError as error:
        raise UsageError(f"--path {args.path}: {error}") from None
    return points


def generate_path_action(bpy, process, obj, prompt: str, points, args) -> GeneratedMotion:
    """The --path file's polyline followed by `prompt`'s locomotion as one action on `obj` (at the
    origin: the file's points are world points), progress per step."""
    path_motion = _module("path_motion")
    origin = [float(v) for v in obj.matrix_world.translation]
    sent = path_motion.checked_path(points, origin)
    seen = [-1]

    def progress(state: dict) -> None:
        done = int(state.get("done") or 0)
        if done != seen[0]:
            seen[0] = done
            _say(f"[path] {done} of {int(state.get('total') or 1)} step(s) made (the speed probe, then each segment)")

    _say(f"[path] '{prompt}' along {args.path} ({path_motion.ground_length(points):.2f} m, {len(sent)} points sent)")
    limits = _module("limits")
    limits.check_served(
        process.served_limits, limits.path_asked(prompt, len(sent), path_motion.backend_ground_length(sent), {})
    )
    answer = process.call(
        lambda client: client.follow_path(
            prompt, sent, seed=args.seed, foot_lock=not args.no_foot_lock, progress=progress
        )
    )
    if answer is None:
        raise BatchError("the backend's path was cancelled")
    settings = {
        "guidance": answer.get("guidance"),
        "iterations": answer.get("iterations"),
        "foot_lock": bool(answer.get("foot_lock", not args.no_foot_lock)),
    }
    action = path_motion.apply_path(bpy.context, obj, answer, prompt, str(args.path.name), settings)
    ((seed, joints),) = _module("motions").sample_joints(answer)
    _say(
        f"[path] '{action.name}': {len(joints)} frames, {answer['path_length']:.2f} m at {answer['speed']:.2f} m/s"
        + ("" if answer.get("reached_end", True) else "; the motion ends before the path does")
    )
    return GeneratedMotion(
        action,
        prompt,
        seed,
        float(answer.get("fps") or 20.0),
        joints,
        path={
            "file": str(args.path.absolute()),
            "path_length": float(answer["path_length"]),
            "speed": float(answer["speed"]),
            "seconds": float(answer["seconds"]),
            "reached_end": bool(answer.get("reached_end", True)),
        },
    )


def check_arguments(args) -> None:
    """UsageError for arguments outside the add-on's limits (lamp_blender/limits.py, the panel's too)
    or files that cannot be written."""
    limits = _module("limits")
    if args.seconds is not None and not 0 < args.seconds <= limits.MAX_SECONDS:
        raise UsageError(f"--seconds must be in (0, {limits.MAX_SECONDS:g}]; got {args.seconds:g}")
    if not 1 <= args.samples <= limits.MAX_SAMPLES:
        raise UsageError(f"--samples must be 1 to {limits.MAX_SAMPLES}; got {args.samples}")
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
    for flag, path in (
        ("--out", args.out),
        ("--bvh", args.bvh),
        ("--fbx", args.fbx),
        ("--joints", args.joints),
        ("--summary", args.summary),
    ):
        if path is not None:
            _check_creatable(flag, path, path if path.is_dir() or not path.suffix else path.parent)


def _check_creatable(flag: str, path: Path, folder: Path) -> None:
    """`folder` exists or can be made (its missing folders are created when the first file is
    written): the nearest existing one above it is a folder this process may write in."""
    existing = folder.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: cannot write in {existing} (permission denied)")


NUMPY_MISSING = (
    "numpy is missing from this Python ({python}): Debian's and Ubuntu's Blender use the system's, "
    "so install the package python3-numpy (sudo apt-get install python3-numpy); in a virtual "
    "environment: pip install numpy"
)


def require_numpy() -> None:
    """BatchError naming the package to install when numpy cannot be imported (checked before the
    backend starts: everything that reads or writes motion needs it)."""
    try:
        import numpy  # noqa: F401
    except ImportError:
        raise BatchError(NUMPY_MISSING.format(python=sys.executable or "unknown")) from None


def _package() -> str:
    """The add-on package, parent of this file's headless/; as a Blender --python script (no package),
    the checkout is put on sys.path."""
    if __package__:
        return __package__.rpartition(".")[0]
    checkout = Path(__file__).resolve().parents[2]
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
        with _output_naming(temp, path):
            write(str(temp))
        if not temp.is_file():
            raise BatchError(f"Blender wrote nothing to {path}")
        os.replace(temp, path)
    finally:
        for leftover in (temp, temp.with_name(temp.name + "1")):
            if leftover.exists():
                leftover.unlink()


@contextlib.contextmanager
def _output_naming(temp: Path, path: Path):
    """What Blender's exporters and its save print while writing `temp` ("BVH Exported: .x.123.ab.bvh",
    "Info: Saved copy as ...") comes out naming `path`, the file the user asked for: standard output
    is caught at its file descriptor (Blender's C code writes there too), then passed on, blank lines
    dropped, with the temporary name replaced."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):  # no real standard output: nothing to rename
        yield
        return
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            _flush_c_stdout()
            os.dup2(saved, 1)
            os.close(saved)
            caught.seek(0)
            text = caught.read().decode("utf-8", errors="replace")
            for old, new in (
                (str(temp), str(path)),
                (str(temp.absolute()), str(path.absolute())),
                (temp.name, path.name),
            ):
                text = text.replace(old, new)
            for line in text.splitlines():
                if line.strip():
                    print(line, flush=True)


def _flush_c_stdout() -> None:
    """Blender's C reports sit in the C library's buffer until flushed (POSIX; elsewhere they stay)."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):
        pass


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
                _atomic_export(
                    path,
                    lambda p: bpy.ops.export_anim.bvh(
                        filepath=p, frame_start=first, frame_end=last, rotate_mode="NATIVE", root_transform_only=True
                    ),
                )
            else:
                _atomic_export(
                    path,
                    lambda p: bpy.ops.export_scene.fbx(
                        filepath=p,
                        use_selection=True,
                        object_types={"ARMATURE"},
                        add_leaf_bones=False,
                        bake_anim=True,
                        bake_anim_use_all_actions=False,
                        bake_anim_use_nla_strips=False,
                    ),
                )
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
    return {**first, "actions": [m.summary() for m in generated], "warnings": match_warnings(generated)}


def match_warnings(generated: list[GeneratedMotion]) -> list[str]:
    """One line per motion whose LaMP match is below the bundle's calibrated threshold."""
    return [
        f"'{m.action.name}': LaMP's match {m.match:.3f} is below the bundle's calibrated {m.match_threshold:.3f}: "
        f"{_module('motions').UNKNOWN_WARNING}"
        for m in generated
        if m.low_match
    ]


def write_summary(path: Path, content: dict) -> None:
    text = json.dumps(content, indent=2, ensure_ascii=False) + "\n"
    _atomic_export(path, lambda p: Path(p).write_text(text, encoding="utf-8"))
    _say(f"wrote {path}")


def save_blend(bpy, path: Path) -> None:
    """Save a copy of the file as `path` atomically (a temporary file beside it, then a rename)."""
    _atomic_export(path, lambda p: bpy.ops.wm.save_as_mainfile(filepath=p, copy=True))


def run(args) -> int:
    path = read_path(args)
    segments = read_sequence(args)
    prompts = [] if segments is not None or path is not None else read_prompts(args)
    check_arguments(args)
    require_numpy()
    started = time.monotonic()
    backend_process = _module("backend_process")
    jobs = _module("jobs")
    session = _module("session")
    config = session.default_config()
    python = os.environ.get("LAMP_BACKEND_PYTHON") or config.python
    if not python:
        raise BatchError(
            f"no backend interpreter: {session.PACKAGE_ROOT.parent}/.venv/bin/python is missing "
            "(run ./run_tests or scripts/setup_env.sh once) or set LAMP_BACKEND_PYTHON"
        )
    config = backend_process.BackendConfig(
        python=python, bundle=str(args.bundle.absolute()) if args.bundle else "", library_root=config.library_root
    )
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
        limits = _module("limits")
        for prompt in prompts:  # all of them before anything is made
            limits.check_served(process.served_limits, limits.generate_asked(prompt, args.seconds, args.samples, {}))
        bpy.ops.wm.read_homefile(use_empty=True)
        obj = rig.create_smpl_armature(bpy.context)
        generated: list[GeneratedMotion] = []
        for number, prompt in enumerate(prompts, 1):
            _say(f"[{number}/{len(prompts)}] generating {args.samples} x '{prompt}'")
            answer = process.call(
                lambda client: client.generate(
                    prompt,
                    seconds=args.seconds,
                    seed=args.seed,
                    samples=args.samples,
                    rank=args.rank,
                    foot_lock=not args.no_foot_lock,
                )
            )
            samples = motions.sample_joints(answer)
            hold = motions.count_hold(answer)
            settings = {
                "seconds": args.seconds,
                "guidance": answer.get("guidance"),
                "iterations": answer.get("iterations"),
                "samples": args.samples,
                "foot_lock": bool(answer.get("foot_lock", not args.no_foot_lock)),
                **motions.count_hold_settings(hold),
            }
            matches, threshold = motions.sample_matches(answer), motions.match_threshold(answer)
            _, made = motions.apply_samples(
                bpy.context, obj, samples, prompt, settings, matches=matches, threshold=threshold
            )
            fps = float(answer.get("fps") or _module("skeleton_data").FPS)
            generated += [
                GeneratedMotion(
                    action, prompt, seed, fps, joints, match=match, match_threshold=threshold, count_hold=hold
                )
                for action, (seed, joints), match in zip(made, samples, matches)
            ]
            _say(f"[{number}/{len(prompts)}] {motions.describe_actions(made)}: {len(samples[0][1])} frames")
            if hold is not None and hold["held"]:
                _say(f"[{number}/{len(prompts)}] count held: {hold['reason']}")
            warning = motions.match_warning(made)
            if warning:
                _say(f"[{number}/{len(prompts)}] warning: {warning}")
        if segments is not None:
            generated.append(generate_sequence_action(bpy, process, obj, segments, args))
        if path is not None:
            generated.append(generate_path_action(bpy, process, obj, args.prompt[0].strip(), path, args))
        if args.caption:
            caption_motions(process, generated)
        _module("action_compat").assign(obj, generated[0].action)
        rig.set_scene_rate(bpy.context.scene, max(m.frames for m in generated))
        export_actions(bpy, obj, generated, args.bvh, args.fbx)
        if args.joints is not None:
            write_joints(generated, args.joints)
        rig.set_scene_rate(bpy.context.scene, generated[0].frames)
        low = match_warnings(generated)
        if low:
            _say(
                f"warning: {len(low)} of {len(generated)} action(s) below the bundle's match threshold: "
                f"{_module('motions').UNKNOWN_WARNING} ({', '.join(repr(m.action.name) for m in generated if m.low_match)})"
            )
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
