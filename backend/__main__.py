"""`python -m backend ...`: see backend/cli.py."""

import os

# Idle OpenMP threads spin by default and slow everything else on a busy machine; set before torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from backend.cli import main  # noqa: E402

raise SystemExit(main())
