"""`python -m backend caption`: captions of motions in a .npy file (needs an m2t stage)."""

from __future__ import annotations

import argparse
from pathlib import Path

from backend.cli.common import open_engine
from backend.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.npy")
    parser.add_argument("--bundle")
    parser.add_argument("--beams", type=int, help="beam search width, 1 = greedy (default: the bundle's)")


def run(args: argparse.Namespace) -> int:
    """Prints one caption per motion in FILE, one per line."""
    from backend.bundle import BundleError

    if args.beams is not None and args.beams < 1:
        raise UserError("--beams must be >= 1")
    engine = open_engine(args.bundle)
    engine.require_stage("m2t")
    motions = read_motions(Path(args.file), engine.bundle.num_joints, engine.bundle.feature_dim)
    try:
        captions = engine.caption(motions, beams=args.beams)
    except BundleError:
        raise
    except ValueError as error:
        raise UserError(f"{args.file}: {error}") from None
    finally:
        engine.close()
    for caption in captions:
        print(caption)
    return 0


def read_motions(path: Path, num_joints: int, feature_dim: int) -> list:
    """FILE.npy -> motions: joints (T, J, 3), several joints (M, T, J, 3) or features (T, F)."""
    import numpy as np

    try:
        array = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except (OSError, ValueError) as error:
        raise UserError(f"{path}: not a .npy array ({error})") from None
    if array.dtype.kind not in "fiu":
        raise UserError(f"{path}: holds {array.dtype} values, expected numbers")
    if array.ndim == 4 and array.shape[2:] == (num_joints, 3):
        return list(array)
    if (array.ndim == 3 and array.shape[1:] == (num_joints, 3)) or (array.ndim == 2 and array.shape[1] == feature_dim):
        return [array]
    raise UserError(
        f"{path}: shape {array.shape}; expected joints (T, {num_joints}, 3), (M, T, {num_joints}, 3) "
        f"or features (T, {feature_dim})"
    )
