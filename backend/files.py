"""Atomic file writes, content hashes and JSON reading, shared by everything that uses the disk.

A write goes to a temporary file in the destination's folder, is flushed to disk, and is then
renamed over the destination: a crash leaves either the old file or the new one, never half.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np


def _new_file_mode(path: Path) -> int:
    """The mode `path` would get from a plain open(): an existing file's own, else 0o666 less the
    umask (mkstemp makes its files 0o600, which would hide written motion files from other users)."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        return 0o666 & ~_UMASK


def _read_umask() -> int:
    umask = os.umask(0o022)  # reading the umask means setting it, so it is read once, at import
    os.umask(umask)
    return umask


_UMASK = _read_umask()  # at import: before the service starts any thread that could create files


def unwritable_file_reason(path: str | os.PathLike) -> str | None:
    """Why a file could not be written at `path` (checked before long work that ends by writing
    it), or None."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        return "is a folder"
    if not folder.is_dir():
        return f"the folder {folder} does not exist"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"the folder {folder} is not writable"
    return None


def new_directory_mode() -> int:
    """The mode a plain mkdir() gives a folder: 0o777 less the umask (mkdtemp makes 0o700)."""
    return 0o777 & ~_UMASK


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], fsync: bool = True) -> Path:
    """Call `write(handle)` on a temporary binary file beside `path`, then rename it over `path`.
    The file ends up with the mode a plain write would give it.

    `fsync=False` skips forcing the data to disk: for bulk writes into a staging folder that is
    itself renamed into place at the end, where thousands of fsyncs would dominate the time."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(temp, _new_file_mode(path))
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = True) -> Path:
    return atomic_write(path, lambda f: f.write(data), fsync=fsync)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike, value: Any) -> Path:
    return atomic_write_text(path, json.dumps(value, indent=2, sort_keys=True) + "\n")


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    return atomic_write(path, lambda f: np.save(f, array))


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_json(path: str | os.PathLike, error: type[Exception] = ValueError, require_object: bool = False) -> Any:
    """Parse a UTF-8 JSON file. A missing or malformed file (with `require_object`, also one that
    holds anything but a JSON object) raises `error` with a one-line message naming the file."""
    path = Path(path)
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as reason:
        raise error(f"{path}: not valid JSON ({reason})") from None
    if require_object and not isinstance(value, dict):
        raise error(f"{path}: expected a JSON object")
    return value
