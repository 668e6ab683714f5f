"""`python -m backend search`: a motion library searched by text."""

from __future__ import annotations

import argparse
import sys

from backend.cli.common import open_engine
from backend.cli.main import UserError
from backend.text_checks import text_problem


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("text", metavar="TEXT")
    parser.add_argument("--library", required=True)
    parser.add_argument("-k", type=int, default=5, help="number of hits (default 5)")
    parser.add_argument("--bundle")


def run(args: argparse.Namespace) -> int:
    from backend.library import open_library

    if args.k < 1:
        raise UserError("-k must be >= 1")
    if not args.text.strip():
        raise UserError("TEXT is empty")
    problem = text_problem(args.text)
    if problem is not None:
        raise UserError(f"TEXT {problem}")
    engine = open_engine(args.bundle)
    hits = open_library(args.library, engine).search_text(engine, args.text, k=args.k)
    for rank, hit in enumerate(hits, 1):
        print(f"{rank:3d}  {hit.score:+.4f}  {hit.id}  {hit.caption}")
    threshold = engine.calibration.search_threshold
    if threshold is not None and (not hits or hits[0].score < threshold):
        print(f"no close match: the best score is below the bundle's calibrated {threshold:+.4f}", file=sys.stderr)
    return 0
