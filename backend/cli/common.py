"""What several backend commands share: the engine of `--bundle`, the precision option, output checks."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from backend.cli.main import UserError

if TYPE_CHECKING:
    import numpy as np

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


def write_one_motion(args: argparse.Namespace, out: Path, joints: np.ndarray, engine: Engine) -> list[str]:
    """One motion's joints (T, J, 3) to --out and, when asked, --bvh; returns the files written."""
    from backend.files import atomic_save_npy
    from backend.motion.bvh import write_bvh

    atomic_save_npy(out, joints)
    written = [str(out)]
    if args.bvh:
        write_bvh(Path(args.bvh), joints, skeleton=engine.bundle.skeleton, fps=engine.bundle.fps)
        written.append(str(args.bvh))
    return written


def one_motion_summary(
    args: argparse.Namespace, written: list[str], joints: np.ndarray, engine: Engine, defaults: dict
) -> dict:
    """The JSON line's fields that every one-motion command (a sequence, a path) prints."""
    return {
        "files": written,
        "shape": list(joints.shape),
        "frames": int(len(joints)),
        "fps": engine.bundle.fps,
        "seeds": [args.seed],
        "guidance": defaults["guidance"] if args.guidance is None else args.guidance,
        "iterations": defaults["iterations"] if args.iterations is None else args.iterations,
        "foot_lock": not args.no_foot_lock,
        "precision": engine.precision,
    }
