"""Device selection (cuda / mps / cpu) and mixed precision: bf16 autocast on CUDA only."""

from __future__ import annotations

import contextlib
import os

import torch

from training.infra.arguments import DEVICE_CHOICES


def resolve_device(name: str = "auto", local_rank: int | None = None) -> torch.device:
    """`auto` picks cuda, then mps, then cpu; under torchrun each rank takes cuda:LOCAL_RANK."""
    if name not in DEVICE_CHOICES and not name.startswith("cuda:"):
        raise ValueError(f"unknown device {name!r}: expected one of {', '.join(DEVICE_CHOICES)}")
    if name == "auto":
        if torch.cuda.is_available():
            name = "cuda"
        elif getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            name = "mps"
        else:
            name = "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but torch sees no CUDA GPU")
        if name == "cuda":
            rank = local_rank if local_rank is not None else int(os.environ.get("LOCAL_RANK", 0))
            name = f"cuda:{rank}"
        device = torch.device(name)
        torch.cuda.set_device(device)
        return device
    if name == "mps" and not (getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()):
        raise ValueError("device 'mps' requested but this torch has no MPS support here")
    return torch.device(name)


def autocast(device: torch.device) -> contextlib.AbstractContextManager:
    """bf16 autocast on CUDA (the model's loss and codebook stay in fp32); nothing elsewhere."""
    if device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
