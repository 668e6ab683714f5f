"""`python -m training report --bundle DIR`: docs/results.md and training-curve plots from a bundle's evaluations."""

from __future__ import annotations

import argparse

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bundle", required=True, help="a bundle written by `python -m training pipeline`")
    parser.add_argument(
        "--data",
        default=None,
        help="the data folder the bundle was trained on (recorded in the report; the figures come from the bundle)",
    )
    parser.add_argument("--out", default="docs", help="folder for results.md and plots/ (default docs)")


def run(args: argparse.Namespace) -> int:
    from backend.bundle import BundleError
    from training.report import write_report

    try:
        path = write_report(args.bundle, args.out)
    except (BundleError, ValueError) as error:
        raise UserError(str(error)) from None
    print(path)
    return 0
