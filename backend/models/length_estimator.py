"""Motion length from text: classification over token counts from a LaMP text feature (as MoMask's
length estimator), used when the user gives no length.

    estimator(text_features (B, D)) -> logits (B, max_tokens + 1) over token counts 0..max_tokens
    estimator.predict_tokens(text_features, generators=None) -> (B,) token counts in [min_tokens, max_tokens]

Without generators the prediction is the expected count of the predicted distribution, rounded:
on the embedded corpus (measured on the bundle before it was adopted) its test error is 16.4
frames against 18.9 for the most probable count (val 11.8 against 12.9), since a caption's
length is uncertain and the mode lands on one side.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class LengthEstimatorConfig:
    input_dim: int = 256  # LaMP's text embedding width
    hidden: int = 256
    max_tokens: int = 49
    min_tokens: int = 10  # t2m clips are at least 40 frames; kit 24 (6 tokens)
    dropout: float = 0.2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "LengthEstimatorConfig":
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown LengthEstimatorConfig fields: {unknown}")
        return cls(**values)


class LengthEstimator(nn.Module):
    def __init__(self, config: LengthEstimatorConfig):
        super().__init__()
        self.config = config
        h = config.hidden
        self.net = nn.Sequential(
            nn.Linear(config.input_dim, h), nn.LayerNorm(h), nn.GELU(), nn.Dropout(config.dropout),
            nn.Linear(h, h // 2), nn.LayerNorm(h // 2), nn.GELU(), nn.Dropout(config.dropout),
            nn.Linear(h // 2, config.max_tokens + 1),
        )

    def forward(self, text_features: torch.Tensor) -> torch.Tensor:
        if text_features.ndim != 2 or text_features.shape[1] != self.config.input_dim:
            raise ValueError(f"text features must be (batch, {self.config.input_dim}); got {tuple(text_features.shape)}")
        logits = self.net(text_features)
        impossible = torch.arange(logits.shape[1], device=logits.device) < self.config.min_tokens
        return logits.masked_fill(impossible, float("-inf"))

    def loss(self, text_features: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        targets = tokens.clamp(self.config.min_tokens, self.config.max_tokens)
        return F.cross_entropy(self(text_features), targets)

    @torch.no_grad()
    def predict_tokens(self, text_features: torch.Tensor,
                       generators: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """Token counts (B,): the expected count, rounded, or sampled from each sample's generator."""
        was_training = self.training
        self.eval()
        try:
            probs = self(text_features).float().softmax(dim=-1)
        finally:
            self.train(was_training)
        if generators is None:
            counts = torch.arange(probs.shape[1], device=probs.device, dtype=probs.dtype)
            expected = (probs * counts).sum(dim=-1).round().long()
            return expected.clamp(self.config.min_tokens, self.config.max_tokens)
        if len(generators) != probs.shape[0]:
            raise ValueError(f"need one generator per sample: {probs.shape[0]} samples, {len(generators)} generators")
        return torch.stack([torch.multinomial(p.cpu(), 1, generator=g)[0] for p, g in zip(probs, generators)]).to(probs.device)
