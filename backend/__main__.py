"""`python -m backend ...`: see backend/cli/main.py."""

from __future__ import annotations

import os

# Idle OpenMP threads spin by default and slow everything else on a busy machine; set before torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from backend.cli.main import main  # noqa: E402

raise SystemExit(main())
