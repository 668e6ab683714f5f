"""`python -m training preview DIR/ID`: a stick-figure film strip PNG of a corpus clip with its captions."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("clip", help="DIR/ID: a HumanML3D-layout directory and a clip id, e.g. corpus/000012 or corpus/M000012")
    parser.add_argument("--out", help="PNG to write (default: DIR/previews/ID.png)")
    parser.add_argument("--frames", type=int, default=8, help="poses in the strip (default 8)")


def run(args: argparse.Namespace) -> int:
    from training.corpus.preview import load_clip, render_film_strip

    clip = Path(args.clip)
    directory, clip_id = clip.parent, clip.name
    if args.frames < 1:
        raise UserError(f"--frames must be at least 1, got {args.frames}")
    try:
        joints, captions, skeleton, fps = load_clip(directory, clip_id)
    except (FileNotFoundError, ValueError) as error:
        raise UserError(str(error)) from None
    out = Path(args.out) if args.out else directory / "previews" / f"{clip_id}.png"
    render_film_strip(joints, captions, out, skeleton=skeleton, fps=fps, frames=args.frames, title=clip_id)
    print(out)
    return 0
