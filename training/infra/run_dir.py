"""A run directory: config.json (what was trained on what), metrics.jsonl, checkpoints/, model.safetensors.

config.json names the data directory and its skeleton, the runs this run builds on (e.g. a T2M run
names its VQ and LaMP runs), the preset and the model config, so every later command can find
everything from the run alone.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from training.infra.files import atomic_write_json, atomic_write_text, read_json

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINTS_DIR = "checkpoints"
MODEL_FILE = "model.safetensors"


class RunDirectory:
    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def checkpoints(self) -> Path:
        return self.path / CHECKPOINTS_DIR

    @property
    def model_path(self) -> Path:
        """The final weights, written when training stops."""
        return self.path / MODEL_FILE

    def exists(self) -> bool:
        return self.config_path.is_file()

    def write_config(self, config: dict[str, Any]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        self.checkpoints.mkdir(exist_ok=True)
        atomic_write_json(self.config_path, config)

    def read_config(self) -> dict[str, Any]:
        return read_json(self.config_path, require_object=True)

    def append_metrics(self, record: dict[str, Any]) -> None:
        with open(self.metrics_path, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(record, sort_keys=True) + "\n")

    def read_metrics(self) -> list[dict[str, Any]]:
        if not self.metrics_path.is_file():
            return []
        records = []
        for line in self.metrics_path.read_text(encoding="utf-8").splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut short by a kill
        return records

    def truncate_metrics(self, last_step: int) -> None:
        """Drop records past `last_step`: a resumed run repeats those steps."""
        if not self.metrics_path.is_file():
            return
        kept = [r for r in self.read_metrics() if r.get("step", 0) <= last_step]
        atomic_write_text(self.metrics_path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in kept))


def _with_new_defaults(previous: dict[str, Any], sections: dict[str, type]) -> dict[str, Any]:
    """Settings added to a section's dataclass (config key -> class) after a run started take
    their defaults, which reproduce what the run did, so that it still resumes."""
    from dataclasses import MISSING, fields

    upgraded = dict(previous)
    for key, config_type in sections.items():
        section = previous.get(key)
        if not isinstance(section, dict):
            continue
        added = {}
        for f in fields(config_type):
            if f.name not in section and (f.default is not MISSING or f.default_factory is not MISSING):
                added[f.name] = f.default if f.default is not MISSING else f.default_factory()
        upgraded[key] = {**section, **added}
    return json.loads(json.dumps(upgraded))  # tuples become lists, as in the file


def start_or_resume(
    run: RunDirectory,
    config: dict[str, Any],
    *,
    resume: bool,
    must_match: tuple[str, ...],
    is_main: bool,
    on_create=None,
    model_config: type | None = None,
) -> dict[str, Any] | None:
    """Write a new run's config (and whatever `on_create(run)` adds), or check an existing one.

    Returns the existing run's config when resuming (for the stage's own further checks), None for
    a new run. A run with progress is never overwritten: it needs `resume`, and resuming with
    different settings (`must_match` keys of config.json) is refused, since the schedule and the
    checkpoints would no longer agree. Settings added to TrainConfig (config key "train") or to
    `model_config` (key "model") since the run started take their defaults before the comparison.
    Under torch.distributed only the main rank writes; callers put a barrier after this.
    """
    from training.infra.checkpoint import checkpoint_dirs

    has_progress = run.model_path.is_file() or bool(checkpoint_dirs(run.checkpoints))
    if run.exists() and has_progress:
        if not resume:
            raise FileExistsError(
                f"{run.path} already holds a run; pass --resume to continue it or choose another --out"
            )
        from training.infra.config import TrainConfig

        sections = {"train": TrainConfig, **({"model": model_config} if model_config is not None else {})}
        previous = _with_new_defaults(run.read_config(), sections)
        config = json.loads(json.dumps(config))  # tuples become lists, as in the file
        for key in must_match:
            if previous.get(key) != config.get(key):
                raise ValueError(
                    f"{run.config_path}: '{key}' differs from this invocation "
                    f"({previous.get(key)!r} vs {config.get(key)!r}); resume with the same settings"
                )
        return previous
    if is_main:
        if on_create is not None:
            run.path.mkdir(parents=True, exist_ok=True)
            on_create(run)
        run.write_config(config)
    return None
