"""`python -m backend generate TEXT --path FILE`: locomotion along a polyline."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from backend.cli.common import checked_outputs, one_motion_summary, open_engine, write_one_motion
from backend.cli.main import UserError
from backend.text_checks import text_problem

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """TEXT --path FILE: locomotion for TEXT along the file's polyline (`backend.follow_path`; one
    `x z` or `x y z` a line, metres, Y up), written as a single sample is: joints float32 (T, J, 3)
    and optional BVH; progress per step on stderr."""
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
    out = checked_outputs(args)
    engine = open_engine(args.bundle, args.precision)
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
    written = write_one_motion(args, out, result.joints, engine)
    if not result.reached_end:
        print(
            f"warning: the motion ends {result.path_length - result.warp.travelled:.2f} m before the path does",
            file=sys.stderr,
        )
    fields = {
        "path_length": round(result.path_length, 4),
        "speed": round(result.speed, 4),
        "seconds": round(result.seconds, 4),
        "reached_end": bool(result.reached_end),
    }
    print(json.dumps({**one_motion_summary(args, written, result.joints, engine, defaults), **fields}))
    return 0
