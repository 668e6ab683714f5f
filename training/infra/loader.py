"""A resumable, shardable data order: epoch e is DistributedSampler's permutation for (seed, e);
the position counts the batches already consumed in the epoch, so a resumed run continues with the
very next batch.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from training.infra.distributed import DistContext


class ResumableLoader:
    """Endless iteration over batches of `dataset`; `state()` / `load_state()` give its position.

    A resumed run gets bit-identical batches when the dataset's draws are a function of (seed, epoch,
    index) (training.data's datasets, told the epoch through `set_epoch`), with any num_workers; a
    dataset drawing from the global RNGs resumes exactly with num_workers=0 (the trainer checkpoints
    those RNGs).
    """

    def __init__(
        self,
        dataset: Dataset,
        batch_size: int,
        collate_fn: Callable[[list[Any]], Any] | None,
        seed: int,
        context: DistContext = DistContext(),
        num_workers: int = 0,
        pin_memory: bool = False,
    ):
        self.dataset = dataset
        self.batch_size = batch_size
        self.collate_fn = collate_fn
        self.num_workers = num_workers
        self.pin_memory = pin_memory
        self.sampler = DistributedSampler(
            dataset, num_replicas=context.world_size, rank=context.rank, shuffle=True, seed=seed, drop_last=False
        )
        if len(self.sampler) < batch_size:
            raise ValueError(
                f"the data has {len(self.sampler)} samples per process, fewer than the batch size {batch_size}"
            )
        self.epoch = 0
        self.position = 0

    @property
    def batches_per_epoch(self) -> int:
        return len(self.sampler) // self.batch_size  # the last partial batch is dropped

    def state(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}

    def load_state(self, state: dict[str, int]) -> None:
        self.epoch = int(state["epoch"])
        self.position = int(state["position"])

    def _epoch_batches(self) -> list[list[int]]:
        self.sampler.set_epoch(self.epoch)
        if hasattr(self.dataset, "set_epoch"):
            # Data sets whose draws depend on (seed, epoch, index) see the new epoch.
            self.dataset.set_epoch(self.epoch)
        indices = list(self.sampler)
        n = self.batches_per_epoch
        return [indices[i * self.batch_size : (i + 1) * self.batch_size] for i in range(n)]

    def __iter__(self) -> Iterator[Any]:
        while True:
            remaining = self._epoch_batches()[self.position :]
            if remaining:
                loader = DataLoader(
                    self.dataset,
                    batch_sampler=remaining,
                    collate_fn=self.collate_fn,
                    num_workers=self.num_workers,
                    pin_memory=self.pin_memory,
                    # Its own generator, so creating the iterator leaves the global RNG untouched.
                    generator=torch.Generator().manual_seed(self.epoch),
                )
                for batch in loader:
                    self.position += 1
                    yield batch
            self.epoch += 1
            self.position = 0
