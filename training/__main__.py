"""`python -m training <command>`: the corpus, the stage trainers, evaluation, the pipeline."""

import os

# OpenMP threads that spin while waiting for each other make torch 10-20x slower per step on a
# busy 2-core machine; passive waiting costs nothing when the machine is idle. It must be set
# before torch is first imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from training.cli.main import main  # noqa: E402

raise SystemExit(main())
