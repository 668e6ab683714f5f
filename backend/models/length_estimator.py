"""Motion length from text: classification over token counts from a LaMP text feature (as MoMask's
length estimator), used when the user gives no length.

    inputs = estimator.inputs(lamp.encode_text, captions)  # (B, feature_dim)
    estimator(inputs) -> logits (B, max_tokens + 1) over token counts 0..max_tokens
    estimator.predict_tokens(inputs, generators=None) -> (B,) token counts in [min_tokens, max_tokens]

Without generators the prediction is the expected count of the predicted distribution, rounded:
on the embedded corpus (measured on the bundle before it was adopted) its test error is 16.4
frames against 18.9 for the most probable count (val 11.8 against 12.9), since a caption's
length is uncertain and the mode lands on one side.

With `count_slots`, the inputs are LaMP's embedding of the caption with its counts replaced by
"several" (backend.models.numerals) followed by its first counts as numbers, so that a count it
never saw with an action ("claps five times" when training had four and six) lands between the
lengths of its neighbours instead of near the count whose embedding is closest (three). On the
embedded corpus (two seeds each): test error 3.74 / 3.96 tokens against 4.05 / 4.31 without
counts, and on the held-out "claps five times" clips (true mean 22.2 tokens) 2.39 / 2.86 against
3.45 / 3.74, predicted means 20.6 / 22.6 against 18.9.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from backend.models.numerals import COUNT_FEATURES, extract_counts
from backend.models.t2m import count_rows

COUNT_WIDTH = 1 + COUNT_FEATURES  # a present-count flag, then the count's features


@dataclass(frozen=True)
class LengthEstimatorConfig:
    input_dim: int = 256  # LaMP's text embedding width
    hidden: int = 256
    max_tokens: int = 49
    min_tokens: int = 10  # t2m clips are at least 40 frames; kit 24 (6 tokens)
    dropout: float = 0.2
    count_slots: int = 0  # the caption's first counts read as numbers; 0: its embedding alone

    def __post_init__(self) -> None:
        if self.count_slots < 0:
            raise ValueError(f"count_slots must be >= 0; got {self.count_slots}")

    @property
    def feature_dim(self) -> int:
        return self.input_dim + self.count_slots * COUNT_WIDTH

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
            nn.Linear(config.feature_dim, h),
            nn.LayerNorm(h),
            nn.GELU(),
            nn.Dropout(config.dropout),
            nn.Linear(h, h // 2),
            nn.LayerNorm(h // 2),
            nn.GELU(),
            nn.Dropout(config.dropout),
            nn.Linear(h // 2, config.max_tokens + 1),
        )

    def inputs(self, encode_text: Callable[[list[str]], torch.Tensor], texts: Sequence[str]) -> torch.Tensor:
        """(B, feature_dim) inputs for captions, given LaMP's text encoder (list of texts -> (B,
        input_dim) embeddings): the captions' embeddings, or with count_slots the embeddings of
        the captions with their counts replaced, followed by the counts."""
        texts = list(texts)
        if not self.config.count_slots:
            return encode_text(texts).float()
        counted = [extract_counts(text) for text in texts]
        embeddings = encode_text([c.text for c in counted]).float()
        counts = count_rows([c.counts for c in counted], self.config.count_slots, COUNT_WIDTH)
        return torch.cat([embeddings, counts.flatten(1).to(embeddings.device)], dim=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.ndim != 2 or features.shape[1] != self.config.feature_dim:
            raise ValueError(
                f"length estimator inputs must be (batch, {self.config.feature_dim}); got {tuple(features.shape)}"
            )
        logits = self.net(features)
        impossible = torch.arange(logits.shape[1], device=logits.device) < self.config.min_tokens
        return logits.masked_fill(impossible, float("-inf"))

    def loss(self, features: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        targets = tokens.clamp(self.config.min_tokens, self.config.max_tokens)
        return F.cross_entropy(self(features), targets)

    @torch.no_grad()
    def predict_tokens(
        self, features: torch.Tensor, generators: Sequence[torch.Generator] | None = None
    ) -> torch.Tensor:
        """Token counts (B,): the expected count, rounded, or sampled from each sample's generator."""
        was_training = self.training
        self.eval()
        try:
            probs = self(features).float().softmax(dim=-1)
        finally:
            self.train(was_training)
        if generators is None:
            counts = torch.arange(probs.shape[1], device=probs.device, dtype=probs.dtype)
            expected = (probs * counts).sum(dim=-1).round().long()
            return expected.clamp(self.config.min_tokens, self.config.max_tokens)
        if len(generators) != probs.shape[0]:
            raise ValueError(f"need one generator per sample: {probs.shape[0]} samples, {len(generators)} generators")
        return torch.stack([torch.multinomial(p.cpu(), 1, generator=g)[0] for p, g in zip(probs, generators)]).to(
            probs.device
        )
