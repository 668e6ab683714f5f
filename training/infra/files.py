"""File helpers for training: the atomic writes of backend.files, and JSON reading with clear errors."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from backend.files import (  # noqa: F401  (re-exported)
    atomic_save_npy,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    sha256_file,
)


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; a missing or malformed file raises ValueError naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
