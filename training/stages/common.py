"""What the four stages do alike around their own training: start or resume a run folder, and open a
trained run (or a bundle) again.

    prepare_run(run, config, resume=..., context=..., must_match=..., ...)   config.json written or checked
    check_same_weights / check_skeleton    a stage's checks of the runs it builds on
    is_bundle(path, run_only=..., refusal=...)   a bundle or a run folder, for load_<stage>
    open_run(run_dir, stage) -> (RunDirectory, config)
    trained_state(run) -> (state dict, weights path)   final weights, else the newest checkpoint
    run_normalizer(run, config), current_step(run)
    WarmStart   the trained weights a run starts from (`lamp|t2m --init-from`)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from safetensors.torch import load_file

from backend.motion.normalize import Normalizer
from training.infra import DistContext, RunDirectory, load_latest_checkpoint, start_or_resume
from training.infra.checkpoint import MODEL_FILE, Checkpoint

# A stage that owns its normalisation (vq, and lamp after it) writes it next to config.json.
MEAN_FILE = "mean.npy"
STD_FILE = "std.npy"


@dataclass(frozen=True)
class WarmStart:
    """A trained model's weights that a new run starts from, and where they came from (recorded in
    the run's config.json as `init_from`, so a resume from other weights is refused)."""

    source: Path
    weights_sha256: str
    state: dict

    def record(self) -> dict:
        return {"path": str(self.source), "weights_sha256": self.weights_sha256}


def check_same_shape(source: Path, model: str, trained_config: object, config: object, fields: Sequence[str]) -> None:
    """Refuse a warm start whose trained `model` (LaMP, T2M) differs from this run's in `fields`,
    naming each field with both values."""
    differing = [
        f"{name} {getattr(trained_config, name)} (this run: {getattr(config, name)})"
        for name in fields
        if getattr(trained_config, name) != getattr(config, name)
    ]
    if differing:
        raise ValueError(f"--init-from {source}: its {model} has another shape: " + ", ".join(differing))


# -- starting or resuming a run --------------------------------------------------------------------
def prepare_run(
    run: RunDirectory,
    config: dict,
    *,
    resume: bool,
    context: DistContext,
    must_match: tuple[str, ...],
    normalizer: Normalizer | None = None,
    model_config: type | None = None,
    check: Callable[[dict], None] | None = None,
) -> None:
    """Write a new run's config.json (and `normalizer` as MEAN_FILE / STD_FILE), or check a resumed
    run's against `config`: `start_or_resume` on the `must_match` keys, then the stage's own
    `check(previous config)`. Every rank checks; the barrier comes last."""
    previous = start_or_resume(
        run,
        config,
        resume=resume,
        must_match=must_match,
        is_main=context.is_main,
        on_create=None if normalizer is None else lambda r: normalizer.save(r.path, MEAN_FILE, STD_FILE),
        model_config=model_config,
    )
    if previous is not None and check is not None:
        check(previous)
    context.barrier()


def check_same_weights(run: RunDirectory, previous: dict, config: dict, key: str, name: str) -> None:
    """A resumed run must build on the weights it started with (`builds_on[key]`, a SHA-256)."""
    if previous["builds_on"][key] != config["builds_on"][key]:
        raise ValueError(f"{run.config_path}: the {name} weights differ from those the run started with")


def check_skeleton(
    data_dir: str | os.PathLike, skeleton: str, source: str, source_dir: str | os.PathLike, source_config: dict
) -> None:
    """The data must be of the skeleton that the `source` run ("VQ", "LaMP") was trained on."""
    trained = source_config["data"]["skeleton"]
    if skeleton != trained:
        raise ValueError(f"{data_dir} holds {skeleton} data; the {source} run {source_dir} was trained on {trained}")


# -- opening a trained run -------------------------------------------------------------------------
def is_bundle(path: str | os.PathLike, run_only: str | os.PathLike | None = None, refusal: str = "") -> bool:
    """Whether `path` is a bundle rather than a run folder. A bundle brings its own earlier stages, so
    `run_only` (an option that only a run takes, such as another VQ run) is refused with `refusal`."""
    from backend.bundle import is_bundle_dir

    if not is_bundle_dir(path):
        return False
    if run_only:
        raise ValueError(refusal)
    return True


def open_run(run_dir: str | os.PathLike, stage: str) -> tuple[RunDirectory, dict]:
    """A trained run's folder and config.json; ValueError if it is not a run of `stage`."""
    run = RunDirectory(run_dir)
    if not run.exists():
        raise ValueError(f"{run.path} is not a run directory (no {run.config_path.name})")
    config = run.read_config()
    if config.get("stage") != stage:
        raise ValueError(f"{run.config_path}: stage is {config.get('stage')!r}, expected {stage!r}")
    return run, config


def newest_checkpoint(run: RunDirectory, missing: str | None = None) -> Checkpoint:
    """The run's newest readable checkpoint, without optimiser state. Without one, ValueError: the run
    has `missing` (default "neither model.safetensors") nor a checkpoint."""
    checkpoint, _ = load_latest_checkpoint(run.checkpoints, with_optimizer=False)
    if checkpoint is None:
        raise ValueError(f"{run.path} has {missing or 'neither ' + run.model_path.name} nor a checkpoint")
    return checkpoint


def trained_state(
    run: RunDirectory, candidates: Sequence[Path] | None = None, missing: str | None = None
) -> tuple[dict[str, torch.Tensor], Path]:
    """The weights of the first of `candidates` that exists (default: the run's final
    model.safetensors), else of its newest checkpoint (`newest_checkpoint`), and the file read."""
    candidates = [run.model_path] if candidates is None else candidates
    weights = next((path for path in candidates if path.is_file()), None)
    if weights is None:
        checkpoint = newest_checkpoint(run, missing)
        return checkpoint.model, checkpoint.path / MODEL_FILE
    try:
        return load_file(str(weights)), weights
    except Exception as error:  # safetensors raises several types for damaged files
        raise ValueError(f"{weights} cannot be read as safetensors: {error}") from None


def run_normalizer(run: RunDirectory, config: dict) -> Normalizer:
    """The normalisation a run was trained with: the files its config.json names, in the run."""
    files = config["normalization"]
    return Normalizer.from_files(run.path / files["mean"], run.path / files["std"], config["data"]["skeleton"])


def current_step(run: RunDirectory) -> int:
    """The step of the run's newest readable checkpoint; 0 without one."""
    checkpoint, _ = load_latest_checkpoint(run.checkpoints, with_optimizer=False)
    return 0 if checkpoint is None else checkpoint.step
