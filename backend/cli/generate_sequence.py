"""`python -m backend generate --sequence FILE`: one continuous motion of the file's segments."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from backend.cli.common import checked_outputs, one_motion_summary, open_engine, write_one_motion
from backend.cli.main import UserError

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """--sequence FILE: one continuous motion of the file's segments (`backend.sequence`), written as
    a single sample is: joints float32 (T, J, 3) and optional BVH; progress per segment on stderr."""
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
    out = checked_outputs(args)
    engine = open_engine(args.bundle, args.precision)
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
    written = write_one_motion(args, out, result.joints, engine)
    segments = [{k: s[k] for k in ("text", "seconds", "start", "end")} for s in result.segments]
    print(json.dumps({**one_motion_summary(args, written, result.joints, engine, defaults), "segments": segments}))
    return 0
