"""Typed training settings shared by every stage; a stage's preset holds one of these."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Mapping, TypeVar

from training.infra.schedule import LRSchedule


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int
    lr: float  # peak learning rate, reached at the end of the warm-up
    total_steps: int  # the schedule's length; --max-steps / --max-minutes may stop earlier
    warmup_steps: int
    schedule: str = "cosine"  # "cosine", "step" or "constant" (see LRSchedule)
    milestones: tuple[int, ...] = ()  # for "step"
    gamma: float = 0.05  # for "step"
    min_lr_ratio: float = 0.0  # for "cosine"
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.99)
    grad_clip: float = 1.0  # max global gradient norm; 0 disables clipping
    checkpoint_every: int = 500
    log_every: int = 20
    keep_checkpoints: int = 2
    num_workers: int = 0  # 0 keeps resume bit-exact
    precision: str = "auto"  # "auto" | "bf16" | "fp32": training.infra.device.uses_bf16

    def __post_init__(self) -> None:
        from training.infra.device import PRECISIONS

        if self.precision not in PRECISIONS:
            raise ValueError(f"train.precision must be one of {PRECISIONS}; got {self.precision!r}")

    def lr_schedule(self) -> LRSchedule:
        return LRSchedule(
            peak_lr=self.lr,
            warmup_steps=self.warmup_steps,
            total_steps=self.total_steps,
            kind=self.schedule,
            milestones=self.milestones,
            gamma=self.gamma,
            min_lr_ratio=self.min_lr_ratio,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


P = TypeVar("P")


def choose_preset(presets: Mapping[str, P], name: str) -> P:
    """The preset called `name`; an unknown name raises ValueError listing the choices."""
    try:
        return presets[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}: choose one of {', '.join(presets)}") from None


def override_preset(preset: P, overrides: Mapping[str, Any] | None, sections: tuple[str, ...] = ("train",)) -> P:
    """`preset` with `overrides` applied: `<section>.<key>` replaces a field of that section's dataclass
    (train.lr, model.width, ...), any other key a field of the preset itself. An unknown field or a
    bad value raises ValueError."""
    overrides = dict(overrides or {})
    changes = {
        section: {key.split(".", 1)[1]: overrides.pop(key) for key in list(overrides) if key.startswith(section + ".")}
        for section in sections
    }
    try:
        for section, fields in changes.items():
            if fields:
                preset = replace(preset, **{section: replace(getattr(preset, section), **fields)})
        return replace(preset, **overrides) if overrides else preset
    except TypeError as error:
        raise ValueError(f"bad preset override: {error}") from None
