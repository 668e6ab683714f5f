"""The command-line arguments every trainer shares (docs/design.md §8)."""

from __future__ import annotations

import argparse
from collections.abc import Iterable

DEVICE_CHOICES = ("auto", "cpu", "cuda", "mps")  # training.infra.device accepts these


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not 0 < value < float("inf"):  # written so that nan, which fails every comparison, is refused too
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def add_training_arguments(parser: argparse.ArgumentParser, presets: Iterable[str]) -> None:
    presets = list(presets)
    parser.add_argument("--data", required=True, help="data folder in the HumanML3D layout")
    parser.add_argument("--out", required=True, help="run directory to create (or continue with --resume)")
    parser.add_argument("--preset", choices=presets, default=presets[0], help="named model + training settings")
    parser.add_argument("--resume", action="store_true", help="continue from the newest good checkpoint in --out")
    parser.add_argument("--max-steps", type=_positive_int, default=None, help="stop after this many steps")
    parser.add_argument("--max-minutes", type=_positive_float, default=None, help="stop after this many minutes")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    parser.add_argument("--device", choices=DEVICE_CHOICES, default="auto", help="default: cuda, then mps, then cpu")
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bar (metrics still go to metrics.jsonl)"
    )
