"""Shared trainer infrastructure, reused by every stage (vq, lamp, t2m, m2t).

    files        atomic_write_bytes/text/json, read_json
    run_dir      RunDirectory: config.json, metrics.jsonl, checkpoints/, model.safetensors
    config       TrainConfig (optimiser + loop settings of a preset), choose_preset, override_preset
    seeding      seed_everything, use_deterministic_algorithms, capture/restore_rng_state
    schedule     LRSchedule (linear warm-up, then cosine / step decay / constant), build_adamw
    checkpoint   save/load checkpoints (safetensors + JSON, atomic, verified), CheckpointError
    device       resolve_device (auto / cuda / mps / cpu), autocast (bf16 on CUDA)
    distributed  init_distributed (torchrun env), DistContext, wrap_model (DDP)
    loader       ResumableLoader: DistributedSampler order with a resumable position
    trainer      Trainer(step_fn=...).fit(resume) -> TrainResult
    arguments    add_training_arguments: --data --out --preset --resume --max-steps --max-minutes --seed --device

Names are imported lazily, so `training.infra.arguments` stays free of torch for `--help`.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "checkpoint": [
        "Checkpoint",
        "CheckpointError",
        "checkpoint_dirs",
        "checkpoint_path",
        "load_checkpoint",
        "load_latest_checkpoint",
        "save_checkpoint",
    ],
    "config": ["TrainConfig", "choose_preset", "override_preset"],
    "device": ["DEVICE_CHOICES", "autocast", "resolve_device"],
    "distributed": ["DistContext", "init_distributed", "shutdown_distributed", "unwrap_model", "wrap_model"],
    "files": ["atomic_write_bytes", "atomic_write_json", "atomic_write_text", "read_json"],
    "loader": ["ResumableLoader"],
    "run_dir": ["RunDirectory", "start_or_resume"],
    "schedule": ["LRSchedule", "build_adamw", "set_lr"],
    "seeding": ["capture_rng_state", "restore_rng_state", "seed_everything", "use_deterministic_algorithms"],
    "trainer": ["StepFn", "Trainer", "TrainResult"],
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'training.infra' has no attribute {name!r}")
    return getattr(importlib.import_module(f"training.infra.{module}"), name)
