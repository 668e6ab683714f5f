"""The backend's command line: info, index, search, serve, generate (needs a t2m stage) and
caption (needs an m2t stage; says so when the bundle lacks it). Bundles are written from training
runs by `python -m training bundle` (the backend reads bundles, never runs).

Errors in the user's input (a missing bundle, a damaged library, bad arguments) print one line
and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from backend.text_checks import text_problem

# The command that writes bundles reads training's run folders, so it lives with training.
BUNDLE_MOVED = "`python -m backend bundle` moved to `python -m training bundle` (same arguments)"


class UserError(Exception):
    """Printed as one line, exit code 2."""


def _engine(bundle: str | None, precision: str = "fp32"):
    from backend.bundle import BundleError
    from backend.service.engine import Engine, default_bundle_path

    path = Path(bundle) if bundle else default_bundle_path()
    try:
        return Engine(path, precision=precision)
    except BundleError as error:
        raise UserError(f"{error}{'' if bundle else ' (pass --bundle DIR)'}") from None


def cmd_info(args) -> int:
    print(json.dumps(_engine(args.bundle).info(), indent=2))
    return 0


def cmd_index(args) -> int:
    from backend.library import LibraryError, build_from_bvh_folder, build_from_humanml3d

    engine = _engine(args.bundle)
    if (Path(args.data_dir) / "new_joint_vecs").is_dir():
        library = build_from_humanml3d(args.data_dir, args.library, engine, split=args.split, replace=args.replace)
    else:
        if args.split:
            raise LibraryError("--split is for HumanML3D-layout folders; a folder of BVH files has no splits")

        def progress(done: int, total: int, stage: str) -> None:
            if stage == "captioning":
                print(f"captioned {done} of {total}", file=sys.stderr, flush=True)

        library = build_from_bvh_folder(args.data_dir, args.library, engine, replace=args.replace, progress=progress)
    print(f"indexed {len(library)} motions into {library.path}")
    return 0


def cmd_search(args) -> int:
    from backend.library import open_library

    if not args.text.strip():
        raise UserError("TEXT is empty")
    problem = text_problem(args.text)
    if problem is not None:
        raise UserError(f"TEXT {problem}")
    engine = _engine(args.bundle)
    hits = open_library(args.library, engine).search_text(engine, args.text, k=args.k)
    for rank, hit in enumerate(hits, 1):
        print(f"{rank:3d}  {hit.score:+.4f}  {hit.id}  {hit.caption}")
    threshold = engine.calibration.search_threshold
    if threshold is not None and (not hits or hits[0].score < threshold):
        print(f"no close match: the best score is below the bundle's calibrated {threshold:+.4f}", file=sys.stderr)
    return 0


def cmd_serve(args) -> int:
    from backend.service.process import HostNotAllowed, serve

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be 0 (any free port) to 65535; got {args.port}")
    try:
        return serve(
            host=args.host,
            port=args.port,
            bundle=args.bundle,
            libraries=args.library_root,
            batching=not args.no_batching,
            parent_pid=args.parent_pid,
            precision=args.precision,
        )
    except (HostNotAllowed, ValueError) as error:
        raise UserError(str(error)) from None
    except OSError as error:  # e.g. the port is taken
        raise UserError(f"cannot listen on {args.host} port {args.port}: {error.strerror or error}") from None


def cmd_generate(args) -> int:
    """Joints float32 (T, J, 3) for one sample, (M, T, J, 3) for several; optional BVH (one file, or
    FILE_<i>.bvh per sample)."""
    import numpy as np

    from backend.files import atomic_save_npy

    if args.path is not None:
        return _generate_path(args)
    if args.sequence is not None or args.text is None:
        return _generate_sequence(args)
    if not args.text.strip():
        raise UserError("TEXT is empty")
    problem = text_problem(args.text)
    if problem is not None:
        raise UserError(f"TEXT {problem}")
    if args.samples < 1:
        raise UserError("--samples must be >= 1")
    out = Path(args.out)
    if out.suffix != ".npy":
        raise UserError(f"--out must name a .npy file; got {out}")
    for option, target in (("--out", out), ("--bvh", Path(args.bvh) if args.bvh else None)):
        if target is not None:  # before generating: a long run must not end in a write that cannot happen
            _check_writable(option, target)
    engine = _engine(args.bundle, args.precision)
    engine.require_stage("t2m")
    from backend.held_generation import generate_held

    try:
        held = generate_held(
            engine,
            args.text,
            seconds=args.seconds,
            frames=args.frames,
            seed=args.seed,
            guidance=args.guidance,
            iterations=args.iterations,
            samples=args.samples,
            rank=args.rank,
            foot_lock=not args.no_foot_lock,
        )
    except ValueError as error:
        raise UserError(str(error)) from None
    finally:
        engine.close()
    generation, count_hold = held.generation, held.summary()
    if count_hold is not None and count_hold["held"]:
        print(f"count held: {count_hold['reason']}", file=sys.stderr)
    joints = generation.joints()
    atomic_save_npy(out, joints[0] if args.samples == 1 else joints)
    written = [str(out)]
    if args.bvh:
        from backend.motion.bvh import write_bvh

        bvh = Path(args.bvh)
        for i, sample in enumerate(generation.samples):
            target = bvh if args.samples == 1 else bvh.with_name(f"{bvh.stem}_{i}{bvh.suffix or '.bvh'}")
            write_bvh(target, sample.joints, skeleton=engine.bundle.skeleton, fps=engine.bundle.fps)
            written.append(str(target))
    print(
        json.dumps(
            {
                "files": written,
                "shape": list(np.shape(joints[0] if args.samples == 1 else joints)),
                "frames": generation.frames,
                "fps": engine.bundle.fps,
                "seeds": [s.seed for s in generation.samples],
                "matches": [round(s.match, 6) for s in generation.samples],
                "match_threshold": engine.calibration.match_threshold,
                "guidance": generation.guidance,
                "iterations": generation.iterations,
                "foot_lock": generation.foot_lock,
                "precision": engine.precision,
                "count_hold": count_hold,
            }
        )
    )
    _warn_low_matches(generation.samples, engine.calibration.match_threshold)
    return 0


def _warn_low_matches(samples, threshold: float | None) -> None:
    """One line on stderr per sample whose LaMP match is below the bundle's calibrated threshold."""
    from backend.calibration import UNKNOWN_WARNING, is_low

    for i, sample in enumerate(samples):
        if is_low(sample.match, threshold):
            print(
                f"warning: sample {i} (seed {sample.seed}): LaMP's match {sample.match:.3f} is below the bundle's "
                f"calibrated {threshold:.3f}: {UNKNOWN_WARNING}",
                file=sys.stderr,
            )


def _generate_sequence(args) -> int:
    """--sequence FILE: one continuous motion of the file's segments (`backend.sequence`), written as
    a single sample is: joints float32 (T, J, 3) and optional BVH; progress per segment on stderr."""
    from backend.files import atomic_save_npy
    from backend.sequence import SequenceError, generate_sequence, read_sequence_file

    if args.sequence is None:
        raise UserError("give TEXT, or --sequence FILE (one `seconds<TAB>prompt` a line)")
    if args.text is not None:
        raise UserError("give TEXT or --sequence FILE, not both")
    for option, given in (
        ("--seconds", args.seconds is not None),
        ("--frames", args.frames is not None),
        ("--samples", args.samples != 1),
        ("--rank", args.rank),
    ):
        if given:
            raise UserError(
                f"{option} does not apply to --sequence: each line gives its segment's seconds, and a "
                "sequence is one motion"
            )
    path = Path(args.sequence)
    try:
        segments = read_sequence_file(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise UserError(f"--sequence {path}: {error.strerror or error}") from None
    except (UnicodeDecodeError, SequenceError) as error:
        raise UserError(f"--sequence {path}: {error}") from None
    out = Path(args.out)
    if out.suffix != ".npy":
        raise UserError(f"--out must name a .npy file; got {out}")
    for option, target in (("--out", out), ("--bvh", Path(args.bvh) if args.bvh else None)):
        if target is not None:  # before generating: a long run must not end in a write that cannot happen
            _check_writable(option, target)
    engine = _engine(args.bundle, args.precision)
    engine.require_stage("t2m")

    def progress(done: int, total: int) -> None:
        print(f"segment {done} of {total} made", file=sys.stderr, flush=True)

    try:
        defaults = engine.generation_defaults()
        result = generate_sequence(
            engine,
            segments,
            seed=args.seed,
            guidance=args.guidance,
            iterations=args.iterations,
            foot_lock=not args.no_foot_lock,
            progress=progress,
        )
    except ValueError as error:  # SequenceError names the segment
        raise UserError(f"--sequence {path}: {error}") from None
    finally:
        engine.close()
    atomic_save_npy(out, result.joints)
    written = [str(out)]
    if args.bvh:
        from backend.motion.bvh import write_bvh

        write_bvh(Path(args.bvh), result.joints, skeleton=engine.bundle.skeleton, fps=engine.bundle.fps)
        written.append(str(args.bvh))
    print(
        json.dumps(
            {
                "files": written,
                "shape": list(result.joints.shape),
                "frames": int(len(result.joints)),
                "fps": engine.bundle.fps,
                "seeds": [args.seed],
                "segments": [{k: s[k] for k in ("text", "seconds", "start", "end")} for s in result.segments],
                "guidance": defaults["guidance"] if args.guidance is None else args.guidance,
                "iterations": defaults["iterations"] if args.iterations is None else args.iterations,
                "foot_lock": not args.no_foot_lock,
                "precision": engine.precision,
            }
        )
    )
    return 0


def _generate_path(args) -> int:
    """TEXT --path FILE: locomotion for TEXT along the file's polyline (`backend.follow_path`; one
    `x z` or `x y z` a line, metres, Y up), written as a single sample is: joints float32 (T, J, 3)
    and optional BVH; progress per step on stderr."""
    from backend.files import atomic_save_npy
    from backend.follow_path import generate_path_follow, read_path_file

    if args.text is None:
        raise UserError('--path FILE needs TEXT: the locomotion to make ("a person walks")')
    for option, given in (
        ("--sequence", args.sequence is not None),
        ("--seconds", args.seconds is not None),
        ("--frames", args.frames is not None),
        ("--samples", args.samples != 1),
        ("--rank", args.rank),
    ):
        if given:
            raise UserError(
                f"{option} does not apply to --path: the path's length and the prompt's speed give the "
                "motion's length, and a path is one motion"
            )
    problem = text_problem(args.text)
    if problem is not None:
        raise UserError(f"TEXT {problem}")
    path = Path(args.path)
    try:
        points = read_path_file(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise UserError(f"--path {path}: {error.strerror or error}") from None
    except (UnicodeDecodeError, ValueError) as error:
        raise UserError(f"--path {path}: {error}") from None
    out = Path(args.out)
    if out.suffix != ".npy":
        raise UserError(f"--out must name a .npy file; got {out}")
    for option, target in (("--out", out), ("--bvh", Path(args.bvh) if args.bvh else None)):
        if target is not None:  # before generating: a long run must not end in a write that cannot happen
            _check_writable(option, target)
    engine = _engine(args.bundle, args.precision)
    engine.require_stage("t2m")

    def progress(done: int, total: int) -> None:
        print(f"step {done} of {total} made" + (" (the speed probe)" if done == 1 else ""), file=sys.stderr, flush=True)

    try:
        defaults = engine.generation_defaults()
        result = generate_path_follow(
            engine,
            args.text,
            points,
            seed=args.seed,
            guidance=args.guidance,
            iterations=args.iterations,
            foot_lock=not args.no_foot_lock,
            progress=progress,
        )
    except ValueError as error:
        raise UserError(f"--path {path}: {error}") from None
    finally:
        engine.close()
    atomic_save_npy(out, result.joints)
    written = [str(out)]
    if args.bvh:
        from backend.motion.bvh import write_bvh

        write_bvh(Path(args.bvh), result.joints, skeleton=engine.bundle.skeleton, fps=engine.bundle.fps)
        written.append(str(args.bvh))
    if not result.reached_end:
        print(
            f"warning: the motion ends {result.path_length - result.warp.travelled:.2f} m before the path does",
            file=sys.stderr,
        )
    print(
        json.dumps(
            {
                "files": written,
                "shape": list(result.joints.shape),
                "frames": int(len(result.joints)),
                "fps": engine.bundle.fps,
                "seeds": [args.seed],
                "path_length": round(result.path_length, 4),
                "speed": round(result.speed, 4),
                "seconds": round(result.seconds, 4),
                "reached_end": bool(result.reached_end),
                "guidance": defaults["guidance"] if args.guidance is None else args.guidance,
                "iterations": defaults["iterations"] if args.iterations is None else args.iterations,
                "foot_lock": not args.no_foot_lock,
                "precision": engine.precision,
            }
        )
    )
    return 0


def _check_writable(option: str, path: Path) -> None:
    from backend.files import unwritable_file_reason

    reason = unwritable_file_reason(path)
    if reason is not None:
        raise UserError(f"{option} {path}: {reason}")


def _read_motions(path: Path, num_joints: int, feature_dim: int) -> list:
    """FILE.npy -> motions: joints (T, J, 3), several joints (M, T, J, 3) or features (T, F)."""
    import numpy as np

    try:
        array = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except (OSError, ValueError) as error:
        raise UserError(f"{path}: not a .npy array ({error})") from None
    if array.dtype.kind not in "fiu":
        raise UserError(f"{path}: holds {array.dtype} values, expected numbers")
    if array.ndim == 4 and array.shape[2:] == (num_joints, 3):
        return list(array)
    if (array.ndim == 3 and array.shape[1:] == (num_joints, 3)) or (array.ndim == 2 and array.shape[1] == feature_dim):
        return [array]
    raise UserError(
        f"{path}: shape {array.shape}; expected joints (T, {num_joints}, 3), (M, T, {num_joints}, 3) "
        f"or features (T, {feature_dim})"
    )


def cmd_caption(args) -> int:
    """Prints one caption per motion in FILE, one per line."""
    from backend.bundle import BundleError

    if args.beams is not None and args.beams < 1:
        raise UserError("--beams must be >= 1")
    engine = _engine(args.bundle)
    engine.require_stage("m2t")
    motions = _read_motions(Path(args.file), engine.bundle.num_joints, engine.bundle.feature_dim)
    try:
        captions = engine.caption(motions, beams=args.beams)
    except BundleError:
        raise
    except ValueError as error:
        raise UserError(f"{args.file}: {error}") from None
    finally:
        engine.close()
    for caption in captions:
        print(caption)
    return 0


def _add_precision(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--precision",
        choices=("fp32", "bf16"),
        default="fp32",
        help="text-to-motion decoding precision: bf16 can be faster for large batches on a GPU or a "
        "CPU with AMX / AVX512-BF16 (slower where bf16 is emulated) and gives other samples for a "
        "seed; the bundle's results are fp32's (default fp32)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m backend", description="LaMP backend: bundles, motion search, the local service."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="say what a bundle holds")
    p.add_argument("--bundle", help="bundle folder (default models/default)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser(
        "index",
        help="build a motion library from a HumanML3D-layout folder or a folder of BVH files (captioned by the bundle)",
    )
    p.add_argument("data_dir", metavar="DATA_DIR")
    p.add_argument("--library", required=True, help="library folder")
    p.add_argument("--split", help="index only this split (train, val, test)")
    p.add_argument("--replace", action="store_true", help="rebuild an existing library")
    p.add_argument("--bundle")
    p.set_defaults(func=cmd_index)

    p = sub.add_parser("search", help="search a motion library by text")
    p.add_argument("text", metavar="TEXT")
    p.add_argument("--library", required=True)
    p.add_argument("-k", type=int, default=5, help="number of hits (default 5)")
    p.add_argument("--bundle")
    p.set_defaults(func=cmd_search)

    p = sub.add_parser("serve", help="run the local HTTP service (loopback only)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0, help="0 picks a free port")
    p.add_argument("--bundle")
    p.add_argument("--library-root", help="folder whose sub-folders are the libraries served by name")
    p.add_argument(
        "--no-batching",
        action="store_true",
        help="run each generate request alone (default: merge simultaneous ones into one pass)",
    )
    _add_precision(p)
    p.add_argument(
        "--parent-pid", type=int, help="also exit when this process ends (the launching process is always watched)"
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser(
        "generate",
        help="text to motion (needs a t2m stage)",
        description="Write joints float32 (T, 22, 3) for one sample, (M, T, 22, 3) for --samples M; "
        "with --sequence FILE instead of TEXT, one motion (T, 22, 3) of the file's "
        "prompts in order.",
    )
    p.add_argument("text", metavar="TEXT", nargs="?", help="the prompt (or --sequence FILE)")
    p.add_argument(
        "--sequence",
        metavar="FILE",
        help="make one continuous motion of several prompts: a text file with one `seconds<TAB>prompt` "
        "a line (# starts a comment), up to 64 segments and 300 s in all",
    )
    p.add_argument(
        "--path",
        metavar="FILE",
        help='make locomotion for TEXT ("a person walks") along a path: a text file with one `x z` or '
        "`x y z` a line (metres, the backend's frame: Y up; # starts a comment); the motion starts "
        "at the first point facing along the path and lasts as long as the path needs",
    )
    length = p.add_mutually_exclusive_group()
    length.add_argument(
        "--seconds",
        type=float,
        help="length in seconds (rounded to 4 frames; at most 9.8); "
        "longer than the prompt's estimated length, a count or an end "
        "in it is held (made at the estimate, then its end state)",
    )
    length.add_argument("--frames", type=int, help="length in frames (a multiple of 4, at most 196)")
    p.add_argument("--seed", type=int, default=0, help="sample i uses seed + i (default 0)")
    p.add_argument("--guidance", type=float, help="eq. 4's alpha, 0 = purely conditional (default: the bundle's)")
    p.add_argument("--iterations", type=int, help="decoding iterations (default: the bundle's)")
    p.add_argument("--samples", type=int, default=1, help="number of motions (default 1)")
    p.add_argument(
        "--rank",
        action="store_true",
        help="order the samples best first by LaMP's match to the text (printed as matches either "
        "way; a warning on stderr for each below the bundle's calibrated threshold)",
    )
    p.add_argument(
        "--no-foot-lock",
        action="store_true",
        help="leave the feet as generated (default: planted feet are pinned where they landed); the "
        "motion is fitted onto the bundle's skeleton either way",
    )
    p.add_argument("--bundle")
    p.add_argument("--out", required=True, metavar="FILE.npy")
    p.add_argument("--bvh", metavar="FILE.bvh", help="also write BVH (FILE_<i>.bvh per sample when several)")
    _add_precision(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser(
        "caption",
        help="caption a motion (needs an m2t stage)",
        description="Print a caption of FILE.npy: joints (T, 22, 3), one line per motion of joints "
        "(M, T, 22, 3), or features (T, 263). Clips past 196 frames are cut to their "
        "first 196.",
    )
    p.add_argument("file", metavar="FILE.npy")
    p.add_argument("--bundle")
    p.add_argument("--beams", type=int, help="beam search width, 1 = greedy (default: the bundle's)")
    p.set_defaults(func=cmd_caption)
    return parser


def main(argv: list[str] | None = None) -> int:
    from backend.bundle import BundleError
    from backend.library import LibraryError
    from backend.models.lamp import BertFolderError

    argv = sys.argv[1:] if argv is None else argv
    if next((arg for arg in argv if not arg.startswith("-")), None) == "bundle":
        print(f"error: {BUNDLE_MOVED}", file=sys.stderr)  # before parsing: its options are not the backend's
        return 2
    args = build_parser().parse_args(argv)
    if getattr(args, "k", 1) < 1:
        print("error: -k must be >= 1", file=sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, BundleError, LibraryError, BertFolderError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
