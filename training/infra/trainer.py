"""The shared training loop: every stage supplies a model, a dataset and a `step_fn`.

    loss, metrics = step_fn(model, batch, device, step)   # forward only; the trainer does the rest

The trainer owns the optimiser (AdamW), the learning-rate schedule, gradient clipping, bf16
autocast on CUDA, DDP under torchrun, the progress bar, metrics.jsonl, checkpoints every
`checkpoint_every` steps and at the stop, and bit-exact resume (model, optimiser, every RNG,
data position). It stops at the schedule's end, `max_steps`, `max_minutes` or Ctrl-C, whichever
comes first, always at a step boundary and with a final checkpoint.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch
from safetensors.torch import save_file
from torch import nn
from torch.utils.data import Dataset
from tqdm import tqdm

from training.infra.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_path,
    load_latest_checkpoint,
    remove_stale_temporaries,
    save_checkpoint,
)
from training.infra.config import TrainConfig
from training.infra.device import autocast
from training.infra.distributed import DistContext, unwrap_model, wrap_model
from training.infra.loader import ResumableLoader
from training.infra.run_dir import RunDirectory
from training.infra.schedule import build_adamw, set_lr
from training.infra.seeding import capture_rng_state, restore_rng_state

# (model, batch, device, step: the optimiser steps taken before this one) -> (loss, metrics)
StepFn = Callable[[nn.Module, Any, torch.device, int], tuple[torch.Tensor, dict[str, float]]]


@dataclass
class TrainResult:
    step: int
    stop_reason: str  # "finished", "max_steps", "max_minutes" or "interrupted"
    checkpoint: str
    resumed_from: int | None


class _StopFlag:
    """Ctrl-C (SIGINT) or SIGTERM asks for a clean stop at the next step boundary."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:  # a second Ctrl-C aborts at once
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor in a (nested) batch to `device`; other values pass through."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {key: _to_device(value, device) for key, value in batch.items()}
    if isinstance(batch, tuple) and hasattr(batch, "_fields"):
        return type(batch)(*(_to_device(value, device) for value in batch))
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(value, device) for value in batch)
    return batch


class Trainer:
    def __init__(
        self,
        *,
        run: RunDirectory,
        model: nn.Module,
        train: TrainConfig,
        dataset: Dataset,
        collate_fn: Callable[[list[Any]], Any] | None,
        step_fn: StepFn,
        device: torch.device,
        seed: int,
        context: DistContext = DistContext(),
        max_steps: int | None = None,
        max_minutes: float | None = None,
        progress: bool = True,
    ):
        self.run = run
        self.model = model.to(device)
        self.train = train
        self.step_fn = step_fn
        self.device = device
        self.seed = seed
        self.context = context
        self.max_steps = max_steps
        self.max_minutes = max_minutes
        self.progress = progress
        self.schedule = train.lr_schedule()
        self.optimizer = build_adamw(self.model, train.lr, train.weight_decay, train.betas)
        self.loader = ResumableLoader(
            dataset, train.batch_size, collate_fn, seed, context, train.num_workers, pin_memory=device.type == "cuda"
        )
        self.step = 0

    # -- checkpoints ------------------------------------------------------------------------
    def _log(self, message: str) -> None:
        if self.context.is_main:
            print(message, file=sys.stderr, flush=True)

    def _restore(self) -> int | None:
        try:
            checkpoint, skipped = load_latest_checkpoint(self.run.checkpoints)
        except CheckpointError as error:
            raise CheckpointError(f"cannot resume: {error}") from None
        for message in skipped:
            self._log(f"warning: {message}; falling back to the previous checkpoint")
        if checkpoint is None:
            self._log(f"no checkpoint in {self.run.checkpoints}: starting from step 0")
            return None
        self._load(checkpoint)
        self._log(f"resumed from {checkpoint.path} (step {checkpoint.step})")
        return checkpoint.step

    def _load(self, checkpoint: Checkpoint) -> None:
        self.model.load_state_dict(checkpoint.model)
        if checkpoint.optimizer is None:
            raise CheckpointError(f"checkpoint {checkpoint.path} has no optimizer state to resume from")
        self.optimizer.load_state_dict(checkpoint.optimizer)
        self.step = checkpoint.step
        state = checkpoint.state
        self.loader.load_state(state["loader"])
        rng_states = state.get("rng", [])
        if len(rng_states) == self.context.world_size:
            restore_rng_state(rng_states[self.context.rank])
        else:
            self._log(
                f"warning: checkpoint written by {len(rng_states)} processes, resuming with "
                f"{self.context.world_size}: the run continues but not bit-exactly"
            )
            torch.manual_seed(self.seed + 7919 * self.step + self.context.rank)

    def save(self) -> str:
        """Checkpoint the current step (rank 0 writes; every rank contributes its RNG state)."""
        rng_states = self.context.gather_objects(capture_rng_state())
        path = str(checkpoint_path(self.run.checkpoints, self.step))
        if self.context.is_main:
            state = {"loader": self.loader.state(), "rng": rng_states, "world_size": self.context.world_size}
            save_checkpoint(
                self.run.checkpoints,
                self.step,
                unwrap_model(self.model).state_dict(),
                self.optimizer.state_dict(),
                state,
                keep_last=self.train.keep_checkpoints,
            )
        self.context.barrier()
        return path

    def export_model(self) -> None:
        """The final weights at the run's top level, for bundles and evaluation."""
        if self.context.is_main:
            tensors = {k: v.detach().contiguous().cpu() for k, v in unwrap_model(self.model).state_dict().items()}
            tmp = self.run.model_path.with_name(f".{self.run.model_path.name}.tmp")
            save_file(tensors, str(tmp))
            tmp.replace(self.run.model_path)
        self.context.barrier()

    def _log_window(self, window: dict[str, list[float]], steps: int, start: float, lr: float, bar: tqdm) -> None:
        """One metrics.jsonl record: the means over the steps since the last record (rank 0's batch);
        a metric that only some of those steps reported is averaged over those."""
        record = {key: sum(values) / len(values) for key, values in window.items()}
        record.update(step=self.step, lr=lr, steps_per_s=steps / max(time.monotonic() - start, 1e-9))
        if self.context.is_main:
            self.run.append_metrics(record)
        bar.set_postfix(loss=f"{record['loss']:.4f}", steps_s=f"{record['steps_per_s']:.2f}")

    # -- the loop ---------------------------------------------------------------------------
    def fit(self, resume: bool = False) -> TrainResult:
        if self.context.is_main:
            remove_stale_temporaries(self.run.checkpoints)
        self.context.barrier()
        resumed_from = self._restore() if resume else None
        if self.context.is_main:
            self.run.truncate_metrics(self.step)

        limit = self.train.total_steps if self.max_steps is None else min(self.max_steps, self.train.total_steps)
        deadline = None if self.max_minutes is None else time.monotonic() + 60.0 * self.max_minutes
        model = wrap_model(self.model, self.context, self.device)
        model.train()

        bar = tqdm(
            total=limit,
            initial=min(self.step, limit),
            disable=not (self.progress and self.context.is_main),
            dynamic_ncols=True,
            desc=f"{self.run.path.name}",
            file=sys.stderr,
        )
        window: dict[str, list[float]] = {}
        window_steps = 0
        window_start = time.monotonic()
        last_saved = self.step if resumed_from is not None else None
        stop_reason = "finished"
        batches = iter(self.loader)
        with _StopFlag() as stop:
            while True:
                if self.step >= self.train.total_steps:
                    stop_reason = "finished"
                    break
                if self.step >= limit:
                    stop_reason = "max_steps"
                    break
                timed_out = deadline is not None and time.monotonic() >= deadline
                if self.context.any_true(timed_out or stop.requested):
                    stop_reason = "interrupted" if stop.requested else "max_minutes"
                    break

                batch = _to_device(next(batches), self.device)
                lr = self.schedule.lr_at(self.step)
                set_lr(self.optimizer, lr)
                self.optimizer.zero_grad(set_to_none=True)
                with autocast(self.device, self.train.precision):
                    loss, metrics = self.step_fn(model, batch, self.device, self.step)
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"loss became {loss.item()} at step {self.step}; lower the learning rate or check the data"
                    )
                loss.backward()
                if self.train.grad_clip > 0:
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.train.grad_clip))
                else:
                    grad_norm = math.nan
                self.optimizer.step()
                self.step += 1

                values = {
                    "loss": float(loss.detach()),
                    "grad_norm": grad_norm,
                    **{k: float(v) for k, v in metrics.items()},
                }
                for key, value in values.items():
                    window.setdefault(key, []).append(value)
                window_steps += 1
                bar.update(1)
                if self.step % self.train.log_every == 0 or self.step == limit:
                    self._log_window(window, window_steps, window_start, lr, bar)
                    window, window_steps, window_start = {}, 0, time.monotonic()
                if self.step % self.train.checkpoint_every == 0:
                    self.save()
                    last_saved = self.step
        if window_steps:  # a stop between two log steps
            self._log_window(window, window_steps, window_start, lr, bar)
        bar.close()
        path = self.save() if last_saved != self.step else str(checkpoint_path(self.run.checkpoints, self.step))
        self.export_model()
        self._log(f"stopped at step {self.step} ({stop_reason}); checkpoint {path}")
        return TrainResult(step=self.step, stop_reason=stop_reason, checkpoint=path, resumed_from=resumed_from)
