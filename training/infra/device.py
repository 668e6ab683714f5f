"""Device selection (cuda / mps / cpu) and mixed precision (bf16 autocast: see `autocast`)."""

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


PRECISIONS = ("auto", "bf16", "fp32")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX or AVX512-BF16). Elsewhere torch emulates
    bf16 on the CPU, which is slower than fp32."""
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(probe() for probe in probes if probe is not None)


def uses_bf16(device: torch.device, precision: str = "auto") -> bool:
    """Training precision -> whether the forward pass runs under bf16 autocast.

    "auto": on CUDA only (the stages' default); "bf16": on CUDA and on CPUs with native bf16 (a 1.6x
    faster LLM step on this project's CPU; emulated elsewhere, so fp32 there); "fp32": never."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}; got {precision!r}")
    if precision == "fp32":
        return False
    if device.type == "cuda":
        return True
    return precision == "bf16" and device.type == "cpu" and cpu_has_native_bf16()


def autocast(device: torch.device, precision: str = "auto") -> contextlib.AbstractContextManager:
    """bf16 autocast where `uses_bf16` says so (losses and the VQ codebook stay in fp32); else nothing."""
    if uses_bf16(device, precision):
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
