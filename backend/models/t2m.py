"""LaMP-T2M: a masked token transformer over VQ code indices (LaMP Stage 3, paper §3.2, eqs. 3-4).

The sequence is [condition prefix; code tokens]. The condition is the frozen LaMP model's query outputs
after they cross-attend to the caption (`LampModel.text_condition`, (B, Q, H)), either mean-pooled
into one prefix token (the official code's choice) or kept as Q prefix tokens, projected to the
transformer's width. Beyond the paper, `text_tokens` > 0 appends the LaMP text transformer's
per-token hidden states of the caption (zero-padded to that many rows) behind them, with their own
projection and a learned vector for the padding rows: a pooled condition keeps which actions a
caption names but not in which order ("X, then Y"); the token states keep the word order.
And `count_tokens` > 0 takes the caption's counts ("five times", "7 steps") out of its words before
it is encoded and gives them as values (`count_rows`: a flag and smooth features of the number per
row) through a small MLP: a sentence encoder does not order numbers, so a count never seen with an
action ("claps five times" beside train's 1-4 and 6) cannot be read from the words.

Also beyond the paper, `positions_from_end` adds to each code position a learned embedding of its
distance to the clip's last real token. Under the decoder-only (causal) mask a position sees only
earlier codes, so with start positions alone it never learns how long the clip is and cannot pace
"jumps three times" to the duration asked for; the distance to the end tells every position the
length (a bidirectional model sees it through the [PAD] mask already).

The code vocabulary is the codebook plus [MASK] and [PAD]; the head predicts codebook entries only,
so nothing but real codes can ever be sampled.

Attention is a real boolean mask (True = may attend), built by `attention_mask`:
- the prefix sees only the prefix (its states do not depend on the codes);
- a code position sees the prefix and the real (non-[PAD]) code positions: all of them
  ("bidirectional") or only itself and earlier ones ("causal", the paper's decoder-only eq. 3);
- [PAD] positions are never attended to. (The official code's "causal mask" is a float tril of ones
  added to the logits, which masks nothing; docs/facts.md lists its other mistakes.)
Training is causal by default; inference takes either mode (`T2MConfig.inference_attention`).

Training (`masked_token_loss`): t ~ U(0, 1), n_mask = max(1, round(n cos(pi t / 2))) of a clip's n
real tokens are chosen at random; BERT-style, 80% of them become [MASK], 10% a random code and 10%
stay; cross-entropy on the masked real tokens only. With probability `condition_dropout` a sample's
condition is replaced by a learned null condition (classifier-free guidance).

Generation (`generate`): all real positions start as [MASK]; each of K iterations predicts every
position, applies guidance at the logits as eq. 4, l = (1 + a) l_c - a l_uc (a = `guidance`; 0 is
purely conditional), keeps the top-k logits (about 10%), samples with Gumbel noise from each sample's
own torch.Generator (noise of a fixed shape per sample, so a sample is the same alone or in any
batch), fills the masked positions, and re-masks the least confident filled positions down to the
cosine schedule. Positions given in `keep` (temporal in-painting) are never masked or changed.

Shapes: B batch, N code tokens (<= max_tokens), C prefix tokens, L = C + N, H condition width,
W width, K codebook size.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from backend.models.dropout import Dropout
from backend.models.dropout import dropout as fast_dropout
from backend.models.numerals import COUNT_FEATURES, count_features

CONDITION_MODES = ("pooled", "queries")
# Where the text condition comes from (the Table 6 ablation): the LaMP query outputs after they
# cross-attend to the caption (ours, the paper's), the LaMP text transformer's pooled output without
# the queries, or the frozen pretrained BERT mean-pooled (the baseline).
CONDITION_SOURCES = ("lamp_queries", "lamp_text", "bert")
ATTENTION_MODES = ("causal", "bidirectional")


@dataclass(frozen=True)
class T2MConfig:
    num_codes: int = 512  # VQ codebook size K
    max_tokens: int = 49  # 196 frames at x4 downsampling
    condition_dim: int = 768  # LaMP hidden width H
    num_queries: int = 49  # LaMP query tokens Q (the prefix length in "queries" mode)
    condition_mode: str = "pooled"  # "pooled": mean of the Q outputs, one prefix token; "queries": all Q
    condition_source: str = "lamp_queries"  # one of CONDITION_SOURCES
    text_tokens: int = 0  # caption token states behind the query condition (0: none, the paper's)
    # Beyond the paper: the caption's first `count_tokens` counts as values behind the text rows,
    # their words replaced before the text is encoded (backend.models.numerals); 0: the paper's.
    count_tokens: int = 0
    # Beyond the paper: each code position also embeds its distance to the clip's end (see the module
    # docstring); False is the paper's model, which knows only positions from the start.
    positions_from_end: bool = False
    width: int = 384
    layers: int = 6
    heads: int = 6
    ff_multiplier: int = 4
    dropout: float = 0.1
    condition_dropout: float = 0.1  # probability of the null condition in training (CFG)
    mask_fraction_random: float = 0.1  # of the masked tokens: replaced by a random code
    mask_fraction_kept: float = 0.1  # of the masked tokens: left as they are
    training_attention: str = "causal"
    inference_attention: str = "causal"  # measured better than bidirectional on the corpus (issue 5 note)
    guidance: float = 4.0  # eq. 4's a (paper: 4 for t2m, 2 for kit)
    iterations: int = 10
    temperature: float = 1.0
    top_k_ratio: float = 0.1  # keep this fraction of the logits when sampling

    def __post_init__(self) -> None:
        if self.condition_mode not in CONDITION_MODES:
            raise ValueError(f"T2MConfig.condition_mode must be one of {CONDITION_MODES}; got {self.condition_mode!r}")
        if self.condition_source not in CONDITION_SOURCES:
            raise ValueError(
                f"T2MConfig.condition_source must be one of {CONDITION_SOURCES}; got {self.condition_source!r}"
            )
        if self.condition_mode == "queries" and self.condition_source != "lamp_queries":
            raise ValueError(
                "T2MConfig: condition_mode 'queries' needs condition_source 'lamp_queries' "
                f"(a {self.condition_source!r} condition is one pooled vector)"
            )
        if self.text_tokens < 0 or (self.text_tokens and self.condition_source != "lamp_queries"):
            raise ValueError(
                "T2MConfig.text_tokens must be >= 0, and > 0 only with condition_source "
                f"'lamp_queries'; got {self.text_tokens} with {self.condition_source!r}"
            )
        if self.count_tokens < 0 or (self.count_tokens and self.condition_dim < 1 + COUNT_FEATURES):
            raise ValueError(
                f"T2MConfig.count_tokens must be >= 0 (> 0 needs condition_dim >= {1 + COUNT_FEATURES}); "
                f"got {self.count_tokens} with condition_dim {self.condition_dim}"
            )
        for name in ("training_attention", "inference_attention"):
            if getattr(self, name) not in ATTENTION_MODES:
                raise ValueError(f"T2MConfig.{name} must be one of {ATTENTION_MODES}; got {getattr(self, name)!r}")
        if self.width % self.heads:
            raise ValueError(f"T2MConfig.width ({self.width}) must be a multiple of heads ({self.heads})")
        if self.num_codes < 2 or self.max_tokens < 1 or self.iterations < 1:
            raise ValueError("T2MConfig: num_codes >= 2, max_tokens >= 1 and iterations >= 1 are required")
        if not 0.0 <= self.mask_fraction_random + self.mask_fraction_kept <= 1.0:
            raise ValueError("T2MConfig: mask_fraction_random + mask_fraction_kept must lie in [0, 1]")
        if not 0.0 < self.top_k_ratio <= 1.0:
            raise ValueError(f"T2MConfig.top_k_ratio must lie in (0, 1]; got {self.top_k_ratio}")

    @property
    def mask_id(self) -> int:
        return self.num_codes

    @property
    def pad_id(self) -> int:
        return self.num_codes + 1

    @property
    def vocab_size(self) -> int:
        return self.num_codes + 2

    @property
    def query_prefix_length(self) -> int:
        return 1 if self.condition_mode == "pooled" else self.num_queries

    @property
    def prefix_length(self) -> int:
        return self.query_prefix_length + self.text_tokens + self.count_tokens

    @property
    def top_k(self) -> int:
        return max(1, round(self.top_k_ratio * self.num_codes))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "T2MConfig":
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown T2MConfig fields: {unknown}")
        return cls(**values)


# ----------------------------------------------------------------------------------------------
# Masks and schedules (pure functions)
# ----------------------------------------------------------------------------------------------


def lengths_to_mask(lengths: torch.Tensor, max_length: int) -> torch.Tensor:
    """(B,) lengths -> (B, max_length) bool, True on the first `length` positions."""
    return torch.arange(max_length, device=lengths.device)[None, :] < lengths[:, None]


def attention_mask(lengths: torch.Tensor, num_tokens: int, prefix_length: int, mode: str) -> torch.Tensor:
    """Boolean self-attention mask (B, L, L), True = the row may attend to the column, L = prefix + tokens.

    The prefix sees the prefix; a code position sees the prefix and the real code positions (only
    itself and earlier ones when `mode` is "causal"); [PAD] columns are never visible. Every row
    sees at least the prefix, so no row is empty."""
    if mode not in ATTENTION_MODES:
        raise ValueError(f"attention mode must be one of {ATTENTION_MODES}; got {mode!r}")
    batch = lengths.shape[0]
    total = prefix_length + num_tokens
    device = lengths.device
    real = lengths_to_mask(lengths, num_tokens)  # (B, N)
    mask = torch.zeros(batch, total, total, dtype=torch.bool, device=device)
    mask[:, :, :prefix_length] = True
    codes_to_codes = real[:, None, :].expand(batch, num_tokens, num_tokens)
    if mode == "causal":
        codes_to_codes = codes_to_codes & torch.ones(num_tokens, num_tokens, dtype=torch.bool, device=device).tril()
    mask[:, prefix_length:, prefix_length:] = codes_to_codes
    return mask


def cosine_schedule(t: torch.Tensor) -> torch.Tensor:
    """Fraction of tokens masked at time t in [0, 1]: cos(pi t / 2)."""
    return torch.cos(0.5 * math.pi * t)


def mask_counts(lengths: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Tokens to mask per clip: max(1, round(n cos(pi t / 2))) of its n real tokens, at most n."""
    counts = torch.round(lengths.float() * cosine_schedule(t)).long()
    return torch.minimum(counts.clamp(min=1), lengths)


def choose_masked_positions(
    lengths: torch.Tensor, counts: torch.Tensor, num_tokens: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(B, N) bool: `counts` positions per row, uniformly among its first `lengths` positions."""
    scores = torch.rand(lengths.shape[0], num_tokens, generator=generator, device=lengths.device)
    scores = scores.masked_fill(~lengths_to_mask(lengths, num_tokens), 2.0)  # padding ranks last
    ranks = scores.argsort(dim=1).argsort(dim=1)
    return ranks < counts[:, None]


class Corruption(NamedTuple):
    inputs: torch.Tensor  # (B, N) long: the model's input ids
    masked: torch.Tensor  # (B, N) bool: positions that carry the loss
    replaced_by_mask: torch.Tensor  # (B, N) bool
    replaced_by_random: torch.Tensor  # (B, N) bool


def corrupt_codes(
    codes: torch.Tensor, lengths: torch.Tensor, config: T2MConfig, generator: torch.Generator | None = None
) -> Corruption:
    """BERT-style corruption of a cosine-scheduled random subset of the real tokens.

    codes (B, N) long with any value at padding (it becomes [PAD]); lengths (B,)."""
    batch, num_tokens = codes.shape
    device = codes.device
    real = lengths_to_mask(lengths, num_tokens)
    t = torch.rand(batch, generator=generator, device=device)
    masked = choose_masked_positions(lengths, mask_counts(lengths, t), num_tokens, generator)
    kind = torch.rand(batch, num_tokens, generator=generator, device=device)
    random_limit = config.mask_fraction_random
    kept_limit = random_limit + config.mask_fraction_kept
    by_random = masked & (kind < random_limit)
    by_mask = masked & (kind >= kept_limit)
    random_codes = torch.randint(0, config.num_codes, (batch, num_tokens), generator=generator, device=device)
    inputs = torch.where(real, codes, torch.full_like(codes, config.pad_id))
    inputs = torch.where(by_random, random_codes, inputs)
    inputs = torch.where(by_mask, torch.full_like(codes, config.mask_id), inputs)
    return Corruption(inputs, masked, by_mask, by_random)


def guided_logits(conditional: torch.Tensor, unconditional: torch.Tensor, guidance: float) -> torch.Tensor:
    """Classifier-free guidance, the paper's eq. 4: (1 + a) l_c - a l_uc; a = 0 gives l_c."""
    if guidance == 0:
        return conditional
    return (1.0 + guidance) * conditional - guidance * unconditional


def top_k_filter(logits: torch.Tensor, k: int) -> torch.Tensor:
    """Logits outside each row's top k become -inf."""
    if k >= logits.shape[-1]:
        return logits
    threshold = logits.topk(k, dim=-1, sorted=False).values.amin(dim=-1, keepdim=True)  # unsorted: faster on the CPU
    return logits.masked_fill(logits < threshold, float("-inf"))


def top_k_noisy_argmax(logits: torch.Tensor, noise: torch.Tensor, k: int) -> torch.Tensor:
    """Per row, argmax(top_k_filter(logits, k) + noise), the same index, without a top-k of every row.

    The unfiltered argmax is the answer whenever it lies in the row's top k (fewer than k logits
    strictly above it: exactly the entries that `top_k_filter` keeps); only the other rows, a few
    percent of a trained model's at the Gumbel noise of sampling, go through the top-k."""
    sampled = (logits + noise).argmax(dim=-1)
    if k >= logits.shape[-1]:
        return sampled
    outside = (logits > logits.gather(-1, sampled[:, None])).sum(dim=-1) >= k
    if bool(outside.any()):
        sampled[outside] = (top_k_filter(logits[outside], k) + noise[outside]).argmax(dim=-1)
    return sampled


# ----------------------------------------------------------------------------------------------
# The transformer
# ----------------------------------------------------------------------------------------------


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.dropout = dropout

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, W) -> stacked queries, keys, values (3, B, heads, L, W / heads)."""
        batch, length, width = x.shape
        return self.qkv(x).view(batch, length, 3, self.heads, width // self.heads).permute(2, 0, 3, 1, 4)

    def _merge(self, y: torch.Tensor) -> torch.Tensor:
        """(B, heads, L, W / heads) -> the output projection of (B, L, W)."""
        batch, _, length, _ = y.shape
        return self.out(y.transpose(1, 2).reshape(batch, length, -1))

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, keep_probs: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        q, k, v = self._heads(x)
        dropout = self.dropout if self.training else 0.0
        # The explicit path also in training with dropout: there SDPA takes its math path on the CPU
        # anyway, with torch's per-element mask, which `backend.models.dropout` draws more cheaply.
        if keep_probs or (dropout > 0 and x.device.type == "cpu"):
            scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
            probs = scores.masked_fill(~mask[:, None], float("-inf")).softmax(dim=-1)
            y = fast_dropout(probs, dropout, self.training) @ v
        else:
            probs = None
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None], dropout_p=dropout)
        return self._merge(y), (probs if keep_probs else None)

    def keys_values(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, L, W) -> this layer's keys and values (B, heads, L, W / heads), for a cached prefix."""
        _, k, v = self._heads(x)
        return k, v

    def attend_after(
        self,
        x: torch.Tensor,
        prefix: tuple[torch.Tensor, torch.Tensor],
        mask: torch.Tensor,
        wanted: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The rows x (B, N, W) attending to [cached prefix keys/values; their own], under the
        additive `mask` (B, 1, N, C + N) of `MaskedTokenTransformer.mask_after_prefix`: the rows of
        the full sequence after the prefix, in eval mode. With `wanted` (B, N) bool only those rows
        come out, (M, W) in the order of `x[wanted]`: the output projection runs on them alone."""
        q, k, v = self._heads(x)
        k, v = torch.cat([prefix[0], k], dim=2), torch.cat([prefix[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.to(q.dtype))  # q's dtype under autocast too
        if wanted is None:
            return self._merge(y)
        return self.out(y.transpose(1, 2)[wanted].flatten(1))  # (M, heads, W / heads) -> (M, W)


class Block(nn.Module):
    """Pre-LayerNorm transformer block."""

    def __init__(self, config: T2MConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(config.width)
        self.attention = SelfAttention(config.width, config.heads, config.dropout)
        self.norm2 = nn.LayerNorm(config.width)
        hidden = config.ff_multiplier * config.width
        self.mlp = nn.Sequential(
            nn.Linear(config.width, hidden), nn.GELU(), nn.Linear(hidden, config.width), Dropout(config.dropout)
        )
        self.dropout = Dropout(config.dropout)

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, keep_probs: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        attended, probs = self.attention(self.norm1(x), mask, keep_probs)
        x = x + self.dropout(attended)
        return x + self.mlp(self.norm2(x)), probs

    def forward_after(
        self,
        x: torch.Tensor,
        prefix: tuple[torch.Tensor, torch.Tensor],
        mask: torch.Tensor,
        wanted: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`forward` for the rows after a cached prefix (see `SelfAttention.attend_after`), eval
        mode; with `wanted` only those rows, (M, W), leave the block."""
        attended = self.attention.attend_after(self.norm1(x), prefix, mask, wanted)
        x = (x if wanted is None else x[wanted]) + attended
        return x + self.mlp(self.norm2(x))


class T2MOutput(NamedTuple):
    logits: torch.Tensor  # (B, N, K) over codebook entries
    attention: list[torch.Tensor] | None  # per layer (B, heads, L, L) when asked for


class T2MLoss(NamedTuple):
    loss: torch.Tensor
    accuracy: torch.Tensor  # of the masked real tokens
    masked_tokens: torch.Tensor  # how many carried the loss


class MaskedTokenTransformer(nn.Module):
    def __init__(self, config: T2MConfig):
        super().__init__()
        self.config = config
        w = config.width
        self.token_embedding = nn.Embedding(config.vocab_size, w)
        self.position_embedding = nn.Parameter(torch.zeros(1, config.max_tokens, w))
        self.prefix_position = nn.Parameter(torch.zeros(1, config.prefix_length, w))
        if config.positions_from_end:
            self.end_position_embedding = nn.Parameter(torch.zeros(1, config.max_tokens, w))
        self.condition_projection = nn.Sequential(
            nn.LayerNorm(config.condition_dim), nn.Linear(config.condition_dim, w)
        )
        self.null_condition = nn.Parameter(torch.zeros(1, config.prefix_length, w))
        if config.text_tokens:
            self.text_projection = nn.Sequential(nn.LayerNorm(config.condition_dim), nn.Linear(config.condition_dim, w))
            self.text_padding = nn.Parameter(torch.zeros(1, 1, w))
        if config.count_tokens:
            self.count_projection = nn.Sequential(nn.Linear(COUNT_FEATURES, w), nn.GELU(), nn.Linear(w, w))
            self.count_padding = nn.Parameter(torch.zeros(1, 1, w))
        self.input_dropout = Dropout(config.dropout)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.layers))
        self.final_norm = nn.LayerNorm(w)
        self.head = nn.Linear(w, config.num_codes)
        self.apply(self._init_weights)
        for parameter in (self.position_embedding, self.prefix_position, self.null_condition):
            nn.init.normal_(parameter, std=0.02)
        if config.positions_from_end:
            nn.init.normal_(self.end_position_embedding, std=0.02)
        if config.text_tokens:
            nn.init.normal_(self.text_padding, std=0.02)
        if config.count_tokens:
            nn.init.normal_(self.count_padding, std=0.02)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)

    # -- the condition ---------------------------------------------------------------------
    def prepare_condition(self, queries: torch.Tensor) -> torch.Tensor:
        """LaMP query outputs (B, Q (+ text_tokens), H) -> the cached form (see `prepare_condition`)."""
        return prepare_condition(queries, self.config)

    def _prefix(self, condition: torch.Tensor, drop: torch.Tensor | None) -> torch.Tensor:
        """Prepared condition (B, C, H), drop (B,) bool (True = the null condition) -> (B, C, W)."""
        if condition.ndim != 3 or condition.shape[1:] != (self.config.prefix_length, self.config.condition_dim):
            raise ValueError(
                f"prepared condition must be (batch, {self.config.prefix_length}, "
                f"{self.config.condition_dim}); got {tuple(condition.shape)}"
            )
        split = self.config.query_prefix_length
        words_end = split + self.config.text_tokens
        prefix = self.condition_projection(condition[:, :split])
        if self.config.text_tokens:
            words = condition[:, split:words_end]
            # zero rows are padding (a real token state comes out of a LayerNorm, never all zeros)
            padding = (words == 0).all(dim=-1, keepdim=True)
            words = torch.where(
                padding, self.text_padding.to(prefix.dtype), self.text_projection(words).to(prefix.dtype)
            )
            prefix = torch.cat([prefix, words], dim=1)
        if self.config.count_tokens:
            rows = condition[:, words_end:]
            present = rows[..., :1] > 0.5  # column 0 flags a count; its features follow (count_rows)
            values = self.count_projection(rows[..., 1 : 1 + COUNT_FEATURES].float()).to(prefix.dtype)
            prefix = torch.cat([prefix, torch.where(present, values, self.count_padding.to(prefix.dtype))], dim=1)
        if drop is not None:
            prefix = torch.where(drop[:, None, None], self.null_condition.to(prefix.dtype), prefix)
        return prefix + self.prefix_position

    # -- forward ---------------------------------------------------------------------------
    def _embed_codes(self, tokens: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """(B, N) ids -> (B, N, W) token + position embeddings (and, with `positions_from_end`, the
        embedding of each position's distance to its clip's last real token), [PAD] past each length."""
        num_tokens = tokens.shape[1]
        real = lengths_to_mask(lengths, num_tokens)
        tokens = torch.where(real, tokens, torch.full_like(tokens, self.config.pad_id))
        x = self.token_embedding(tokens) + self.position_embedding[:, :num_tokens]
        if self.config.positions_from_end:
            to_end = (lengths[:, None] - 1 - torch.arange(num_tokens, device=tokens.device)).clamp(min=0)
            x = x + self.end_position_embedding[0, to_end]
        return x

    def forward(
        self,
        tokens: torch.Tensor,
        lengths: torch.Tensor,
        condition: torch.Tensor,
        drop_condition: torch.Tensor | None = None,
        attention: str | None = None,
        keep_probs: bool = False,
    ) -> T2MOutput:
        """tokens (B, N) ids (codes, [MASK]; anything at padding), lengths (B,), prepared condition
        (B, C, H), drop_condition (B,) bool -> logits (B, N, K). `attention` defaults to the
        training mode while training and the inference mode otherwise."""
        batch, num_tokens = tokens.shape
        if num_tokens > self.config.max_tokens:
            raise ValueError(f"{num_tokens} tokens exceed max_tokens={self.config.max_tokens}")
        if lengths.shape != (batch,) or bool((lengths < 1).any()) or bool((lengths > num_tokens).any()):
            raise ValueError(f"lengths must be (batch,) with values in 1..{num_tokens}; got {lengths.tolist()}")
        if attention is None:
            attention = self.config.training_attention if self.training else self.config.inference_attention
        x = self._embed_codes(tokens, lengths)
        x = torch.cat([self._prefix(condition, drop_condition).to(x.dtype), x], dim=1)
        x = self.input_dropout(x)
        mask = attention_mask(lengths, num_tokens, self.config.prefix_length, attention)
        probs = []
        for block in self.blocks:
            x, p = block(x, mask, keep_probs)
            probs.append(p)
        logits = self.head(self.final_norm(x[:, self.config.prefix_length :]))
        return T2MOutput(logits, probs if keep_probs else None)

    def masked_token_loss(
        self,
        codes: torch.Tensor,
        lengths: torch.Tensor,
        condition: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> T2MLoss:
        """The training objective on this model (see the module-level `masked_token_loss`)."""
        return masked_token_loss(self, self.config, codes, lengths, condition, generator)

    # -- generation ------------------------------------------------------------------------
    def guided(
        self, tokens: torch.Tensor, lengths: torch.Tensor, condition: torch.Tensor, guidance: float, attention: str
    ) -> torch.Tensor:
        """Logits under eq. 4's guidance; one batched pass of conditional and unconditional rows."""
        if guidance == 0:
            return self(tokens, lengths, condition, attention=attention).logits
        batch = tokens.shape[0]
        drop = torch.cat([torch.zeros(batch, dtype=torch.bool), torch.ones(batch, dtype=torch.bool)]).to(tokens.device)
        logits = self(
            tokens.repeat(2, 1), lengths.repeat(2), condition.repeat(2, 1, 1), drop, attention=attention
        ).logits
        return guided_logits(logits[:batch], logits[batch:], guidance)

    # -- the prefix, cached across the iterations of one generation ------------------------------
    # The prefix attends only to itself, so its states in every layer are the same at every
    # iteration: `prefix_cache` computes each layer's prefix keys and values once, and
    # `guided_after_prefix` runs only the code positions against them (eval mode; the same logits
    # as `guided` up to float rounding, at a fraction of the cost when the prefix is long).
    @torch.no_grad()
    def prefix_cache(self, condition: torch.Tensor, guidance: float) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, the prefix's keys and values: B rows, then B null-condition rows when guided."""
        batch = condition.shape[0]
        drop = None
        if guidance != 0:
            condition = condition.repeat(2, 1, 1)
            drop = torch.arange(2 * batch, device=condition.device) >= batch
        x = self._prefix(condition, drop)
        sees_itself = torch.ones(x.shape[0], x.shape[1], x.shape[1], dtype=torch.bool, device=x.device)
        cache = []
        for block in self.blocks:
            cache.append(block.attention.keys_values(block.norm1(x)))
            x, _ = block(x, sees_itself)
        return cache

    def mask_after_prefix(
        self, lengths: torch.Tensor, num_tokens: int, guidance: float, attention: str
    ) -> torch.Tensor:
        """The code rows' attention mask for `guided_after_prefix`, built once per generation: additive
        (0 or -inf) of shape (B or 2B, 1, N, C + N), which SDPA on the CPU takes faster than a bool one."""
        if guidance != 0:
            lengths = lengths.repeat(2)
        prefix = self.config.prefix_length
        visible = attention_mask(lengths, num_tokens, prefix, attention)[:, None, prefix:]
        return torch.zeros(visible.shape, device=lengths.device).masked_fill_(~visible, float("-inf"))

    @torch.no_grad()
    def guided_after_prefix(
        self,
        tokens: torch.Tensor,
        lengths: torch.Tensor,
        cache: list[tuple[torch.Tensor, torch.Tensor]],
        guidance: float,
        attention: str,
        wanted: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`guided` on a `prefix_cache`: logits (B, N, K) under eq. 4's guidance. With `wanted` (B, N)
        bool, only the logits of those positions, (M, K) in the order of `logits[wanted]`: the last
        block past its attention and the head run on those rows alone. `mask`: `mask_after_prefix`'s
        (built here when not given)."""
        num_tokens = tokens.shape[1]
        if guidance != 0:
            tokens = tokens.repeat(2, 1)
            wanted = None if wanted is None else wanted.repeat(2, 1)
        if mask is None:
            mask = self.mask_after_prefix(lengths, num_tokens, guidance, attention)
        x = self._embed_codes(tokens, lengths.repeat(2) if guidance != 0 else lengths)
        last = len(self.blocks) - 1
        for index, (block, layer_cache) in enumerate(zip(self.blocks, cache)):
            x = block.forward_after(x, layer_cache, mask, wanted if index == last else None)
        logits = self.head(self.final_norm(x)).float()  # eq. 4's difference in fp32 under bf16 autocast too
        if guidance == 0:
            return logits
        half = logits.shape[0] // 2  # conditional rows (or samples) first, then the unconditional ones
        return guided_logits(logits[:half], logits[half:], guidance)

    @torch.no_grad()
    def generate(
        self,
        condition: torch.Tensor,
        lengths: torch.Tensor,
        generators: Sequence[torch.Generator],
        *,
        guidance: float | None = None,
        iterations: int | None = None,
        temperature: float | None = None,
        top_k: int | None = None,
        attention: str | None = None,
        keep_codes: torch.Tensor | None = None,
        keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Prepared conditions (B, C, H), token lengths (B,), one generator per sample -> codes
        (B, max(lengths)) long, -1 past each length.

        keep (B, N) bool with keep_codes (B, N): positions whose codes are given (in-painting); they
        are copied to the output unchanged and never masked. Defaults come from the config."""
        c = self.config
        guidance = c.guidance if guidance is None else float(guidance)
        iterations = c.iterations if iterations is None else int(iterations)
        temperature = c.temperature if temperature is None else float(temperature)
        top_k = c.top_k if top_k is None else int(top_k)
        attention = c.inference_attention if attention is None else attention
        if attention not in ATTENTION_MODES:
            raise ValueError(f"attention must be one of {ATTENTION_MODES}; got {attention!r}")
        if iterations < 1 or temperature <= 0 or top_k < 1:
            raise ValueError("iterations >= 1, temperature > 0 and top_k >= 1 are required")
        batch = condition.shape[0]
        device = condition.device
        lengths = lengths.to(device).long()
        if lengths.shape != (batch,) or bool((lengths < 1).any()) or bool((lengths > c.max_tokens).any()):
            raise ValueError(f"lengths must be (batch,) token counts in 1..{c.max_tokens}; got {lengths.tolist()}")
        if len(generators) != batch:
            raise ValueError(f"need one generator per sample: {batch} samples, {len(generators)} generators")
        num_tokens = int(lengths.max())
        real = lengths_to_mask(lengths, num_tokens)
        fixed = torch.zeros_like(real)
        tokens = torch.full((batch, num_tokens), c.mask_id, dtype=torch.long, device=device)
        if keep is not None:
            if keep_codes is None or keep.shape != (batch, num_tokens) or keep_codes.shape != (batch, num_tokens):
                raise ValueError(f"keep and keep_codes must both be (batch, tokens) = {(batch, num_tokens)}")
            fixed = keep.to(device).bool() & real
            given = keep_codes.to(device).long()
            if bool(fixed.any()) and (int(given[fixed].min()) < 0 or int(given[fixed].max()) >= c.num_codes):
                raise ValueError(f"kept codes must lie in [0, {c.num_codes})")
            tokens = torch.where(fixed, given, tokens)
        free = real & ~fixed
        num_free = free.sum(dim=1)
        masked = free.clone()

        # Every sample's uniforms for all iterations in one draw from its own generator (a fixed
        # shape, so a sample's draws do not depend on the rest of the batch). Each code has its own
        # noise, so logits that differ in the last bits (a sample alone or in a batch, in bf16)
        # still draw the same code.
        uniform = torch.stack(
            [
                torch.rand((iterations, c.max_tokens, c.num_codes), generator=generator, device=generator.device)
                for generator in generators
            ]
        ).to(device)[:, :, :num_tokens]  # (B, iterations, N, K)
        was_training = self.training
        self.eval()
        try:
            cache = self.prefix_cache(condition, guidance)
            mask = self.mask_after_prefix(lengths, num_tokens, guidance, attention)
            for step in range(iterations):
                # Only the masked positions are predicted and drawn (fewer at every step); the others
                # keep their tokens and never compete for re-masking.
                rows = self.guided_after_prefix(
                    tokens, lengths, cache, guidance, attention, masked, mask
                ).float()  # (M, K)
                sampled = top_k_noisy_argmax(rows / temperature, _gumbel(uniform[:, step][masked]), top_k)
                tokens = tokens.masked_scatter(masked, sampled)
                chosen_probability = rows.softmax(dim=-1).gather(-1, sampled[:, None])[:, 0]
                confidence = torch.full(tokens.shape, float("inf"), device=device).masked_scatter(
                    masked, chosen_probability
                )
                # How many stay masked after this step: the cosine schedule of the free tokens.
                ratio = math.cos(0.5 * math.pi * (step + 1) / iterations)
                remaining = (
                    torch.round(num_free.float() * ratio).long()
                    if step + 1 < iterations
                    else torch.zeros_like(num_free)
                )
                ranks = confidence.argsort(dim=1, stable=True).argsort(dim=1)
                masked = (ranks < remaining[:, None]) & masked
                tokens = torch.where(masked, torch.full_like(tokens, c.mask_id), tokens)
        finally:
            self.train(was_training)
        return tokens.masked_fill(~real, -1)


def prepare_condition(queries: torch.Tensor, config: T2MConfig) -> torch.Tensor:
    """LaMP query outputs (B, Q, H) -> what the model takes and a cache stores: their mean (B, 1, H)
    in "pooled" mode, the queries themselves (B, Q, H) in "queries" mode. With `text_tokens` > 0 the
    input has that many caption token states (zero rows past the caption) behind the Q outputs, and
    they pass through unchanged, and so do the `count_tokens` rows of `count_rows` behind them."""
    if queries.ndim != 3 or queries.shape[2] != config.condition_dim:
        raise ValueError(f"condition must be (batch, queries, {config.condition_dim}); got {tuple(queries.shape)}")
    behind = config.text_tokens + config.count_tokens
    rows = queries[:, queries.shape[1] - behind :]
    queries = queries[:, : queries.shape[1] - behind]
    if config.condition_mode == "pooled":
        queries = queries.mean(dim=1, keepdim=True)
    elif queries.shape[1] != config.num_queries:
        raise ValueError(f"condition has {queries.shape[1]} query tokens; the model takes {config.num_queries}")
    return torch.cat([queries, rows], dim=1) if behind else queries


def count_rows(counts: Sequence[Sequence[float]], rows: int, width: int) -> torch.Tensor:
    """Counts per caption -> (B, rows, width) condition rows: column 0 is 1 for a count and the
    next columns its `count_features`; the rest, and the rows past a caption's counts, are zero."""
    out = torch.zeros(len(counts), rows, width)
    for row, values in enumerate(counts):
        for slot, value in enumerate(list(values)[:rows]):
            out[row, slot, 0] = 1.0
            out[row, slot, 1 : 1 + COUNT_FEATURES] = torch.tensor(count_features(value))
    return out


def masked_token_loss(
    model: MaskedTokenTransformer | nn.parallel.DistributedDataParallel,
    config: T2MConfig,
    codes: torch.Tensor,
    lengths: torch.Tensor,
    condition: torch.Tensor,
    generator: torch.Generator | None = None,
) -> T2MLoss:
    """Corrupt clean codes (B, N) (any value at padding), predict them under the training attention
    with 10% null conditions, cross-entropy on the masked real tokens. `model` is the transformer or
    its DDP wrapper (called through forward, so gradients synchronise); randomness from `generator`
    (default: torch's global generator, which the trainer checkpoints)."""
    corruption = corrupt_codes(codes, lengths, config, generator)
    drop = torch.rand(codes.shape[0], generator=generator, device=codes.device) < config.condition_dropout
    logits = model(corruption.inputs, lengths, condition, drop, attention=config.training_attention).logits
    targets = codes[corruption.masked]
    chosen = logits[corruption.masked].float()
    loss = F.cross_entropy(chosen, targets)
    accuracy = (chosen.argmax(dim=-1) == targets).float().mean()
    return T2MLoss(loss, accuracy.detach(), corruption.masked.sum())


def _gumbel(uniform: torch.Tensor) -> torch.Tensor:
    """Standard Gumbel noise from uniform samples in [0, 1)."""
    return -torch.log(-torch.log(uniform.clamp(1e-20, 1.0 - 1e-7)))


def make_generators(seeds: Sequence[int], device: torch.device | str = "cpu") -> list[torch.Generator]:
    """One seeded generator per sample."""
    return [torch.Generator(device=device).manual_seed(int(seed)) for seed in seeds]


def inpainting_mask(frame_ranges: Sequence[tuple[int, int]], num_tokens: int, downsample: int = 4) -> torch.Tensor:
    """(N,) bool: the tokens covering the given [start, end) frame ranges (kept when in-painting).

    A token is kept when all its frames lie inside one range, so kept tokens never carry generated
    frames. Prefix: [(0, f)]; suffix: [(f, T)]; middle given, ends generated: [(a, b)]; ends given,
    middle generated ("in-between"): [(0, a), (b, T)]."""
    keep = torch.zeros(num_tokens, dtype=torch.bool)
    for start, end in frame_ranges:
        if start < 0 or end < start:
            raise ValueError(f"bad frame range ({start}, {end})")
        first = -(-start // downsample)
        last = min(end // downsample, num_tokens)
        if last > first:
            keep[first:last] = True
    return keep


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
