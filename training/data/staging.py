"""Writing a data folder whole: everything goes into a marked staging folder beside the target,
which replaces the target only when complete, and never replaces a folder this code did not write."""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import numpy as np

LAYOUT = ("new_joint_vecs", "new_joints", "texts", "keys")
_MARKER = ".lamp-staging"


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def begin(out: Path, owned_by: str, what: str) -> Path:
    """The staging folder for `out` (made empty, with the HumanML3D layout's sub-folders).
    `owned_by`: the file whose presence shows `out` is an earlier result of this writer; any other
    non-empty `out` is refused (FileExistsError). `what` names the writer in messages."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not (out / owned_by).is_file():
        raise FileExistsError(f"{out} exists and is not {what}; refusing to replace it")
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        if not (partial / _MARKER).is_file():
            raise FileExistsError(f"{partial} exists and was not made here; remove it")
        shutil.rmtree(partial)
    for sub in LAYOUT:
        (partial / sub).mkdir(parents=True)
    (partial / _MARKER).write_text("incomplete; safe to delete\n")
    return partial


def finish(partial: Path, out: Path) -> None:
    """Swap the complete staging folder in for `out`."""
    (partial / _MARKER).unlink()
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)


def abandon(partial: Path) -> None:
    shutil.rmtree(partial, ignore_errors=True)
