"""`python -m backend generate`: text to motion (needs a t2m stage); `--sequence` and `--path` are
`backend.cli.generate_sequence` and `backend.cli.generate_path`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from backend.cli import generate_path, generate_sequence
from backend.cli.common import add_precision, checked_outputs, open_engine
from backend.cli.main import UserError
from backend.text_checks import text_problem

if TYPE_CHECKING:
    from backend.generation import MotionSample


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("text", metavar="TEXT", nargs="?", help="the prompt (or --sequence FILE)")
    parser.add_argument(
        "--sequence",
        metavar="FILE",
        help="make one continuous motion of several prompts: a text file with one `seconds<TAB>prompt` "
        "a line (# starts a comment), up to 64 segments and 300 s in all",
    )
    parser.add_argument(
        "--path",
        metavar="FILE",
        help='make locomotion for TEXT ("a person walks") along a path: a text file with one `x z` or '
        "`x y z` a line (metres, the backend's frame: Y up; # starts a comment); the motion starts "
        "at the first point facing along the path and lasts as long as the path needs",
    )
    length = parser.add_mutually_exclusive_group()
    length.add_argument(
        "--seconds",
        type=float,
        help="length in seconds (rounded to 4 frames; at most 9.8); "
        "longer than the prompt's estimated length, a count or an end "
        "in it is held (made at the estimate, then its end state)",
    )
    length.add_argument("--frames", type=int, help="length in frames (a multiple of 4, at most 196)")
    parser.add_argument("--seed", type=int, default=0, help="sample i uses seed + i (default 0)")
    parser.add_argument("--guidance", type=float, help="eq. 4's alpha, 0 = purely conditional (default: the bundle's)")
    parser.add_argument("--iterations", type=int, help="decoding iterations (default: the bundle's)")
    parser.add_argument("--samples", type=int, default=1, help="number of motions (default 1)")
    parser.add_argument(
        "--rank",
        action="store_true",
        help="order the samples best first by LaMP's match to the text (printed as matches either "
        "way; a warning on stderr for each below the bundle's calibrated threshold)",
    )
    parser.add_argument(
        "--no-foot-lock",
        action="store_true",
        help="leave the feet as generated (default: planted feet are pinned where they landed); the "
        "motion is fitted onto the bundle's skeleton either way",
    )
    parser.add_argument("--bundle")
    parser.add_argument("--out", required=True, metavar="FILE.npy")
    parser.add_argument("--bvh", metavar="FILE.bvh", help="also write BVH (FILE_<i>.bvh per sample when several)")
    add_precision(parser)


def run(args: argparse.Namespace) -> int:
    """Joints float32 (T, J, 3) for one sample, (M, T, J, 3) for several; optional BVH (one file, or
    FILE_<i>.bvh per sample)."""
    import numpy as np

    from backend.files import atomic_save_npy

    if args.path is not None:
        return generate_path.run(args)
    if args.sequence is not None or args.text is None:
        return generate_sequence.run(args)
    if not args.text.strip():
        raise UserError("TEXT is empty")
    problem = text_problem(args.text)
    if problem is not None:
        raise UserError(f"TEXT {problem}")
    if args.samples < 1:
        raise UserError("--samples must be >= 1")
    out = checked_outputs(args)
    engine = open_engine(args.bundle, args.precision)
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
    warn_low_matches(generation.samples, engine.calibration.match_threshold)
    return 0


def warn_low_matches(samples: Sequence[MotionSample], threshold: float | None) -> None:
    """One line on stderr per sample whose LaMP match is below the bundle's calibrated threshold."""
    from backend.calibration import UNKNOWN_WARNING, is_low

    for i, sample in enumerate(samples):
        if is_low(sample.match, threshold):
            print(
                f"warning: sample {i} (seed {sample.seed}): LaMP's match {sample.match:.3f} is below the bundle's "
                f"calibrated {threshold:.3f}: {UNKNOWN_WARNING}",
                file=sys.stderr,
            )
