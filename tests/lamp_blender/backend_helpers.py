"""Helpers for the tests that start a real backend process."""

from __future__ import annotations

import sys
from pathlib import Path

from lamp_blender.backend_process import BackendConfig

REPO = Path(__file__).resolve().parents[2]


def backend_config(bundle, library_root, **overrides):
    """The configuration of a backend started from this checkout's interpreter."""
    settings = dict(
        python=sys.executable,
        bundle=str(bundle),
        library_root=str(library_root),
        checkout=str(REPO),
        ready_timeout_s=120.0,
    )
    settings.update(overrides)
    return BackendConfig(**settings)
