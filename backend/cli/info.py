"""`python -m backend info`: what a bundle holds, as JSON."""

from __future__ import annotations

import argparse
import json

from backend.cli.common import open_engine


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bundle", help="bundle folder (default models/default)")


def run(args: argparse.Namespace) -> int:
    print(json.dumps(open_engine(args.bundle).info(), indent=2))
    return 0
