"""What several backend commands share: the engine of `--bundle`, the precision option, output checks."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from backend.cli.main import UserError

if TYPE_CHECKING:
    from backend.service.engine import Engine


def open_engine(bundle: str | None, precision: str = "fp32") -> Engine:
    from backend.bundle import BundleError
    from backend.service.engine import Engine, default_bundle_path

    path = Path(bundle) if bundle else default_bundle_path()
    try:
        return Engine(path, precision=precision)
    except BundleError as error:
        raise UserError(f"{error}{'' if bundle else ' (pass --bundle DIR)'}") from None


def add_precision(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--precision",
        choices=("fp32", "bf16"),
        default="fp32",
        help="text-to-motion decoding precision: bf16 can be faster for large batches on a GPU or a "
        "CPU with AMX / AVX512-BF16 (slower where bf16 is emulated) and gives other samples for a "
        "seed; the bundle's results are fp32's (default fp32)",
    )


def check_writable(option: str, path: Path) -> None:
    from backend.files import unwritable_file_reason

    reason = unwritable_file_reason(path)
    if reason is not None:
        raise UserError(f"{option} {path}: {reason}")


def checked_outputs(args: argparse.Namespace) -> Path:
    """--out (a .npy file) and --bvh, checked before generating: a long run must not end in a write
    that cannot happen. Returns --out."""
    out = Path(args.out)
    if out.suffix != ".npy":
        raise UserError(f"--out must name a .npy file; got {out}")
    for option, target in (("--out", out), ("--bvh", Path(args.bvh) if args.bvh else None)):
        if target is not None:
            check_writable(option, target)
    return out
