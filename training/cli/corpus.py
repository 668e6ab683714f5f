"""`python -m training corpus`: generate the embedded motion-language corpus (HumanML3D layout)."""

from __future__ import annotations

import argparse
import time

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", required=True, help="corpus directory to create (written as OUT.partial, then renamed)"
    )
    parser.add_argument(
        "--motions",
        type=int,
        default=1000,
        help="number of base motions (default 1000); each also gets a mirrored copy M<id>, so the corpus holds twice as many clips",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="random seed; the same seed writes the same bytes (default 0)"
    )
    parser.add_argument(
        "--skeleton",
        choices=("t2m", "kit"),
        default="t2m",
        help="t2m: 22 joints, 20 fps, 263 dims; kit: 21 joints, 12.5 fps, 251 dims",
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="worker processes (default 2); the output does not depend on it"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it already holds files")


def run(args: argparse.Namespace) -> int:
    from training.corpus.writer import CorpusConfig, write_corpus

    config = CorpusConfig(motions=args.motions, seed=args.seed, skeleton=args.skeleton, workers=args.workers)
    try:
        config.validate()
    except ValueError as error:
        raise UserError(str(error)) from None
    start = time.perf_counter()
    try:
        manifest = write_corpus(args.out, config, overwrite=args.overwrite, progress=True)
    except FileExistsError as error:
        raise UserError(str(error)) from None
    seconds = time.perf_counter() - start
    splits = manifest["splits"]
    print(
        f"wrote {manifest['clips']} clips ({manifest['base_motions']} motions + mirrors, {manifest['skeleton']}) "
        f"to {args.out} in {seconds:.1f} s: train {splits['train']}, val {splits['val']}, test {splits['test']} "
        f"(held out {manifest['held_out_clips']})"
    )
    return 0
