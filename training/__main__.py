"""`python -m training <command>`: the corpus, the stage trainers, evaluation, the pipeline."""

from training.cli.main import main

raise SystemExit(main())
