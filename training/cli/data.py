"""`python -m training data`: real data sets converted to the HumanML3D layout, and merged folders.

python -m training data bandai-namco --source DIR --out DIR
python -m training data mix --data DIR[:WEIGHT] --data DIR[:WEIGHT] --out DIR
"""

from __future__ import annotations

import argparse
import time

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", required=True, metavar="DATASET")
    bandai = sub.add_parser("bandai-namco", help="the Bandai Namco Research Motion Dataset (CC BY-NC 4.0)")
    bandai.add_argument("--source", required=True, help="the authors' repository, or its archive extracted")
    bandai.add_argument(
        "--out", required=True, help="folder to write (replaced whole when it is an earlier conversion)"
    )
    bandai.add_argument("--seed", type=int, default=0, help="seed of the captions' wording and the splits")
    bandai.add_argument("--workers", type=int, default=None, help="processes (default: up to 4)")
    bandai.add_argument("--no-progress", action="store_true")
    mix = sub.add_parser("mix", help="merge data folders into one, with a sampling weight each")
    mix.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="DIR[:WEIGHT]",
        help="a data folder in the HumanML3D layout and the weight of its train clips (default 1)",
    )
    mix.add_argument("--out", required=True)


def run(args: argparse.Namespace) -> int:
    start = time.monotonic()
    if args.data_command == "bandai-namco":
        from training.data.bandai_namco import SourceError, convert

        try:
            manifest = convert(
                args.source, args.out, seed=args.seed, workers=args.workers, progress=not args.no_progress
            )
        except (SourceError, FileExistsError) as error:
            raise UserError(str(error)) from None
        clips = manifest["clips"]
        print(
            f"bandai-namco: {manifest['takes']} takes -> {clips['train']} train, {clips['val']} val, "
            f"{clips['test']} test clips (mirrors included; {len(manifest['left_out'])} takes left out) "
            f"in {args.out}, {time.monotonic() - start:.0f} s; every side and direction check passed"
        )
        return 0
    from training.data.errors import DataError
    from training.data.mix import parse_source, write_mix

    try:
        record = write_mix([parse_source(spec) for spec in args.data], args.out)
    except (DataError, ValueError, FileExistsError) as error:
        raise UserError(str(error)) from None
    parts = ", ".join(f"{s['name']} x{s['weight']:g} ({s['clips']['train']} train)" for s in record["sources"])
    print(f"mix: {parts} -> {args.out}")
    return 0
