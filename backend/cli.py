"""The backend's command line: bundle, info, index, search, serve, generate (needs a t2m stage) and
caption (needs an m2t stage; says so when the bundle lacks it).

Errors in the user's input (a missing bundle, a damaged library, bad arguments) print one line
and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from backend.text_checks import text_problem


class UserError(Exception):
    """Printed as one line, exit code 2."""


def _engine(bundle: str | None, precision: str = "fp32"):
    from backend.bundle import BundleError
    from backend.engine import Engine, default_bundle_path

    path = Path(bundle) if bundle else default_bundle_path()
    try:
        return Engine(path, precision=precision)
    except BundleError as error:
        raise UserError(f"{error}{'' if bundle else ' (pass --bundle DIR)'}") from None


def cmd_bundle(args) -> int:
    from backend.bundle import write_bundle

    bundle = write_bundle(args.out, vq_run=args.vq, lamp_run=args.lamp, t2m_run=args.t2m, m2t_run=args.m2t)
    print(json.dumps(bundle.info(), indent=2))
    return 0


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
    return 0


def cmd_serve(args) -> int:
    from backend.server import HostNotAllowed, serve

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be 0 (any free port) to 65535; got {args.port}")
    try:
        return serve(host=args.host, port=args.port, bundle=args.bundle, libraries=args.library_root,
                     batching=not args.no_batching, parent_pid=args.parent_pid, precision=args.precision)
    except (HostNotAllowed, ValueError) as error:
        raise UserError(str(error)) from None
    except OSError as error:  # e.g. the port is taken
        raise UserError(f"cannot listen on {args.host} port {args.port}: {error.strerror or error}") from None


def cmd_generate(args) -> int:
    """Joints float32 (T, J, 3) for one sample, (M, T, J, 3) for several; optional BVH (one file, or
    FILE_<i>.bvh per sample)."""
    import numpy as np

    from backend.files import atomic_save_npy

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
    try:
        generation = engine.generate([args.text], seconds=args.seconds, frames=args.frames, seed=args.seed,
                                     guidance=args.guidance, iterations=args.iterations, samples=args.samples,
                                     rank=args.rank, foot_lock=not args.no_foot_lock)[0]
    except ValueError as error:
        raise UserError(str(error)) from None
    finally:
        engine.close()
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
    print(json.dumps({"files": written, "shape": list(np.shape(joints[0] if args.samples == 1 else joints)),
                      "frames": generation.frames, "fps": engine.bundle.fps, "seeds": [s.seed for s in generation.samples],
                      **({"matches": [round(s.match, 6) for s in generation.samples]} if args.rank else {}),
                      "guidance": generation.guidance, "iterations": generation.iterations,
                      "foot_lock": generation.foot_lock, "precision": engine.precision}))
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
    raise UserError(f"{path}: shape {array.shape}; expected joints (T, {num_joints}, 3), (M, T, {num_joints}, 3) "
                    f"or features (T, {feature_dim})")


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
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="text-to-motion decoding precision: bf16 can be faster for large batches on a GPU or a "
                        "CPU with AMX / AVX512-BF16 (slower where bf16 is emulated) and gives other samples for a "
                        "seed; the bundle's results are fp32's (default fp32)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m backend", description="LaMP backend: bundles, motion search, the local service.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("bundle", help="write a model bundle from stage runs")
    p.add_argument("--vq", required=True, help="Stage 1 (VQ-VAE) run directory")
    p.add_argument("--lamp", required=True, help="Stage 2 (LaMP) run directory")
    p.add_argument("--t2m", help="Stage 3 (text-to-motion) run directory")
    p.add_argument("--m2t", help="Stage 4 (captioner) run directory")
    p.add_argument("--out", required=True, help="the new bundle folder")
    p.set_defaults(func=cmd_bundle)

    p = sub.add_parser("info", help="say what a bundle holds")
    p.add_argument("--bundle", help="bundle folder (default models/default)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("index", help="build a motion library from a HumanML3D-layout folder or a folder of BVH "
                                     "files (captioned by the bundle)")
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
    p.add_argument("--no-batching", action="store_true",
                   help="run each generate request alone (default: merge simultaneous ones into one pass)")
    _add_precision(p)
    p.add_argument("--parent-pid", type=int,
                   help="also exit when this process ends (the launching process is always watched)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("generate", help="text to motion (needs a t2m stage)",
                       description="Write joints float32 (T, 22, 3) for one sample, (M, T, 22, 3) for --samples M.")
    p.add_argument("text", metavar="TEXT")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--seconds", type=float, help="length in seconds (rounded to 4 frames; at most 9.8)")
    length.add_argument("--frames", type=int, help="length in frames (a multiple of 4, at most 196)")
    p.add_argument("--seed", type=int, default=0, help="sample i uses seed + i (default 0)")
    p.add_argument("--guidance", type=float, help="eq. 4's alpha, 0 = purely conditional (default: the bundle's)")
    p.add_argument("--iterations", type=int, help="decoding iterations (default: the bundle's)")
    p.add_argument("--samples", type=int, default=1, help="number of motions (default 1)")
    p.add_argument("--rank", action="store_true",
                   help="order the samples best first by LaMP's match to the text (printed as matches)")
    p.add_argument("--no-foot-lock", action="store_true",
                   help="leave the feet as generated (default: planted feet are pinned where they landed); the "
                        "motion is fitted onto the bundle's skeleton either way")
    p.add_argument("--bundle")
    p.add_argument("--out", required=True, metavar="FILE.npy")
    p.add_argument("--bvh", metavar="FILE.bvh", help="also write BVH (FILE_<i>.bvh per sample when several)")
    _add_precision(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("caption", help="caption a motion (needs an m2t stage)",
                       description="Print a caption of FILE.npy: joints (T, 22, 3), one line per motion of joints "
                                   "(M, T, 22, 3), or features (T, 263). Clips past 196 frames are cut to their "
                                   "first 196.")
    p.add_argument("file", metavar="FILE.npy")
    p.add_argument("--bundle")
    p.add_argument("--beams", type=int, help="beam search width, 1 = greedy (default: the bundle's)")
    p.set_defaults(func=cmd_caption)
    return parser


def main(argv: list[str] | None = None) -> int:
    from backend.bundle import BundleError
    from backend.library import LibraryError
    from backend.models.lamp import BertFolderError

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
