"""Dropout with a cheaper random mask on the CPU.

On the CPU torch draws one random number per element for a dropout mask (`bernoulli_`, about 8 ns
an element on 2 cores): a quarter of a small T2M training step went there. Here one 64-bit draw
from torch's generator gives four 16-bit lanes, and a lane keeps its element when it lies at or
above p x 2^16: the same Bernoulli(1 - p) keep mask, with p rounded to a multiple of 2^-16, drawn
from the same (seeded, checkpointed) generator: the same distribution as torch's mask, not the
same draws. Other devices use torch's own dropout, which is fast there.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

_LANE_BITS = 16
_LANES_PER_DRAW = 64 // _LANE_BITS
_LANE_LOW = -(1 << (_LANE_BITS - 1))


def _check_probability(p: float) -> float:
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"dropout probability must be in [0, 1], got {p}")
    return p


def keep_mask(
    shape: torch.Size | tuple[int, ...],
    p: float,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A dropout mask of `shape`: 1 / (1 - p) where an element is kept (probability 1 - p), else 0."""
    p = _check_probability(p)
    dropped_lanes = round(p * (1 << _LANE_BITS))  # of the 2^16 lane values, those that drop
    if dropped_lanes == 1 << _LANE_BITS:
        if p == 1.0:
            return torch.zeros(shape, dtype=dtype, device=device)
        # p within 2^-17 of 1, which 16-bit lanes cannot tell from 1
        return torch.empty(shape, dtype=dtype, device=device).bernoulli_(1.0 - p, generator=generator) / (1.0 - p)
    count = math.prod(shape)
    draws = -(-count // _LANES_PER_DRAW)
    bits = torch.randint(-(1 << 63), (1 << 63) - 1, (draws,), dtype=torch.int64, device=device, generator=generator)
    lanes = bits.view(torch.int16)[:count].view(shape)
    # the scale of the probability the lanes realise, so that the mask's mean is exactly 1
    scale = (1 << _LANE_BITS) / ((1 << _LANE_BITS) - dropped_lanes)
    return (lanes >= _LANE_LOW + dropped_lanes).to(dtype) * scale


def dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """`torch.nn.functional.dropout(x, p, training)`, with `keep_mask`'s mask on the CPU."""
    p = _check_probability(p)
    if not training or p == 0.0:
        return x
    if x.device.type != "cpu":
        return F.dropout(x, p, True)
    return x * keep_mask(x.shape, p, dtype=x.dtype, device=x.device)


class Dropout(nn.Module):
    """`torch.nn.Dropout` through `dropout` (no parameters, so state dicts are unchanged)."""

    def __init__(self, p: float = 0.5):
        super().__init__()
        self.p = _check_probability(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"
