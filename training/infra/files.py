"""File helpers for training: backend.files' atomic writes, hashes and JSON reading with clear errors."""

from __future__ import annotations

from backend.files import (  # noqa: F401  (re-exported)
    atomic_save_npy,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    read_json,
    sha256_file,
)
