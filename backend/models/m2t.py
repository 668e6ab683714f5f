"""LaMP-M2T: motion captioning with a causal language model behind a soft prefix (paper §3.4).

    query outputs of the frozen LaMP Q-Former (B, Q, H)
      -> Linear(H -> E)                      Q soft tokens in the LLM's input space
    [+ frozen VQ encoder tokens (B, N, C), averaged over windows of k
      -> LayerNorm + Linear(C -> E)          ceil(N_max / k) soft tokens, a learned pad past the clip
         [+ GELU + Linear(E -> E)]           with motion_projector_layers = 2]
      -> [prefix; caption tokens; EOS] -> causal LLM with LoRA (peft) on q_proj / v_proj

Training target: the caption followed by the end-of-sequence token; the prefix positions and the
padding are masked out of the loss. Decoding: greedy or beam search over a batch of motions, up to
`max_new_tokens`, stopping at end-of-sequence. With beams and a LaMP model, the caption kept is the
finished beam LaMP's motion-text similarity ranks first (`rerank_by_lamp`; `M2TConfig.rerank`):
on the corpus this names the right action families more often than the likeliest beam. Captions
sampled from the captioner can join the beams as candidates (`M2TConfig.rerank_samples`).

The bracketed part is ours (`M2TConfig.motion_token_stride`; 0 = the paper's prefix, the queries
alone). The query tokens summarise a clip as a whole: on the corpus a small probe on them names the
action families of test clips of two and three actions 64% and 28% of the time, against 88% and 86%
for a probe on the VQ encoder's tokens, which keep when each action happens. With those tokens
behind the queries the LLM reads the order of a composition as well as LaMP's summary of it.

Trained parameters: the projections (and the motion-token pad) and the LoRA adapter only.
`Captioner.state_dict()` holds just those, so checkpoints, model.safetensors and bundles never copy
the base LLM (which is referenced by its source, see backend/models/llm.py). The base LLM's weights
stay bit-identical.

LaMP stays frozen: its query outputs (and the VQ tokens) for a clip never change, so a trainer can
compute them once per clip and train on the cache (`CaptionerInputs`). The paper's option of
fine-tuning the Q-Former together with the captioner is not offered (it would forbid the cache and
triple the cost of a step on a CPU).

Shapes: B batch, Q queries, H LaMP hidden width, E the LLM's embedding width, T caption tokens.

Entry points for the backend:
    load_captioner(config, weights, lamp_model=None, device="cpu", cache_dir=None) -> Captioner
    Captioner.caption(inputs=None, *, features=None, lengths=None, beams=None,
                      max_new_tokens=None, rerank=None) -> list[str]
    Captioner.caption_candidates(...) -> list[list[str]]   every finished beam, likeliest first
    Captioner.sample_captions(inputs, count) -> list[list[str]]   seeded samples per motion
    captioner_inputs(lamp_model, features, lengths) -> CaptionerInputs   what the captioner reads
    lamp_query_outputs(lamp_model, features, lengths) -> (B, Q, H)
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import torch
from torch import nn

from backend.models.dropout import Dropout
from backend.models.lamp import max_over_queries_similarity
from backend.models.llm import load_llm

if TYPE_CHECKING:
    from numpy.typing import ArrayLike
    from torch.nn.modules.module import _IncompatibleKeys
    from transformers import PreTrainedTokenizerBase

    from backend.models.lamp import LampModel


@dataclass(frozen=True)
class M2TConfig:
    llm: str = ""  # a Hugging Face folder or a .gguf file; "" = the packaged SmolLM2-135M-Instruct
    query_dim: int = 384  # width H of LaMP's query outputs (the BERT's hidden size)
    num_queries: int = 49
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    lora_targets: tuple[str, ...] = ("q_proj", "v_proj")
    max_caption_tokens: int = 32  # caption tokens in training, the end-of-sequence token included
    beams: int = 5  # default decoding: beam search with this many beams (1 = greedy)
    max_new_tokens: int = 32
    # With beams > 1 and a LaMP model: keep, of the candidates (the finished beams, and the samples
    # below), the caption that LaMP's motion-text similarity matches best to the motion, rather
    # than the most likely one. The beams come for free; scoring them is one small text-encoder
    # pass (see `rerank_by_lamp`); the samples cost a second decoding pass.
    rerank: bool = True
    # Beyond the paper: with beams > 1 and reranking, this many captions sampled at
    # `sample_temperature` join the finished beams as LaMP's candidates. Beams are near-paraphrases
    # of one reading; samples add other readings (another family, a third action) for LaMP to weigh.
    # Sample k of every motion draws from its own generator seeded `sample_seed + k`, so a motion's
    # candidates do not depend on the rest of its batch (and every motion's k-th sample shares
    # that noise stream).
    rerank_samples: int = 0
    sample_temperature: float = 1.0
    sample_seed: int = 0
    # Beyond the paper (see the module docstring): k >= 1 puts the frozen VQ encoder's tokens,
    # averaged over windows of k, behind the queries in the prefix; 0 = the queries alone.
    motion_token_stride: int = 0
    motion_dim: int = 512  # width C of the VQ encoder's tokens
    # Linear layers that map the VQ tokens into the LLM's input space: 1 = LayerNorm + Linear;
    # 2 = LayerNorm + Linear + GELU + Linear (LLaVA-1.5's two-layer projector, which read images better
    # than one linear layer). The query outputs always take the paper's single linear projection.
    motion_projector_layers: int = 1
    max_motion_tokens: int = 49  # VQ tokens of the longest clip (max frames / the VQ's downsampling)

    def __post_init__(self) -> None:
        for name in (
            "query_dim",
            "num_queries",
            "lora_rank",
            "max_caption_tokens",
            "beams",
            "max_new_tokens",
            "motion_dim",
            "max_motion_tokens",
            "motion_projector_layers",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"M2TConfig.{name} must be >= 1; got {getattr(self, name)}")
        if self.rerank_samples < 0:
            raise ValueError(f"M2TConfig.rerank_samples must be >= 0; got {self.rerank_samples}")
        if not self.sample_temperature > 0:
            raise ValueError(f"M2TConfig.sample_temperature must be > 0; got {self.sample_temperature}")
        if self.motion_token_stride < 0:
            raise ValueError(f"M2TConfig.motion_token_stride must be >= 0; got {self.motion_token_stride}")
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"M2TConfig.lora_dropout must be in [0, 1); got {self.lora_dropout}")
        if not self.lora_targets:
            raise ValueError("M2TConfig.lora_targets must name at least one module")

    def to_dict(self) -> dict:
        values = asdict(self)
        values["lora_targets"] = list(self.lora_targets)
        return values

    @classmethod
    def from_dict(cls, values: dict) -> "M2TConfig":
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown M2TConfig fields: {unknown}")
        values = dict(values)
        if "lora_targets" in values:
            values["lora_targets"] = tuple(values["lora_targets"])
        return cls(**values)

    @property
    def reads_motion_tokens(self) -> bool:
        return self.motion_token_stride > 0

    @property
    def motion_prefix_tokens(self) -> int:
        """Soft tokens that the VQ tokens take in the prefix (0 when they are not read)."""
        return -(-self.max_motion_tokens // self.motion_token_stride) if self.reads_motion_tokens else 0


@dataclass(frozen=True)
class CaptionerInputs:
    """What the captioner reads of a batch of motions, all computed by frozen models: LaMP's query
    outputs (B, Q, H) and, for a captioner that reads them, the VQ encoder's tokens (B, N, C), zero
    past each clip's `lengths` (B,). Index it like a tensor to take rows."""

    queries: torch.Tensor
    tokens: torch.Tensor | None = None
    lengths: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.queries.ndim != 3:
            raise ValueError(f"query outputs must be (batch, queries, width); got {tuple(self.queries.shape)}")
        if (self.tokens is None) != (self.lengths is None):
            raise ValueError("VQ tokens and their lengths come together")
        if self.tokens is not None and (
            self.tokens.ndim != 3
            or self.lengths.shape != (self.queries.shape[0],)
            or self.tokens.shape[0] != self.queries.shape[0]
        ):
            raise ValueError(
                f"VQ tokens must be (batch, tokens, width) with one length per clip; got "
                f"{tuple(self.tokens.shape)} and {tuple(self.lengths.shape)} for "
                f"{self.queries.shape[0]} clips"
            )

    def __len__(self) -> int:
        return self.queries.shape[0]

    def __getitem__(self, rows: slice | torch.Tensor | ArrayLike) -> "CaptionerInputs":
        if not isinstance(rows, slice):
            rows = torch.as_tensor(rows)
            rows = rows.nonzero().reshape(-1) if rows.dtype == torch.bool else rows.long().reshape(-1)
        if self.tokens is None:
            return CaptionerInputs(self.queries[rows])
        return CaptionerInputs(self.queries[rows], self.tokens[rows], self.lengths[rows])

    def to(self, device: torch.device | str) -> "CaptionerInputs":
        if self.tokens is None:
            return CaptionerInputs(self.queries.to(device))
        return CaptionerInputs(self.queries.to(device), self.tokens.to(device), self.lengths.to(device))

    @staticmethod
    def cat(parts: Sequence["CaptionerInputs"]) -> "CaptionerInputs":
        """Rows of several batches in one (VQ tokens zero-padded to the longest)."""
        queries = torch.cat([part.queries for part in parts])
        if any(part.tokens is None for part in parts):
            return CaptionerInputs(queries)
        longest = max(part.tokens.shape[1] for part in parts)
        tokens = torch.cat(
            [nn.functional.pad(part.tokens, (0, 0, 0, longest - part.tokens.shape[1])) for part in parts]
        )
        return CaptionerInputs(queries, tokens, torch.cat([part.lengths for part in parts]))


def as_captioner_inputs(inputs: "CaptionerInputs | torch.Tensor") -> CaptionerInputs:
    """A tensor of query outputs (B, Q, H) is the input of a captioner that reads only those."""
    return inputs if isinstance(inputs, CaptionerInputs) else CaptionerInputs(inputs)


@torch.no_grad()
def captioner_inputs(
    lamp_model: LampModel, features: torch.Tensor, lengths: torch.Tensor, with_tokens: bool = True
) -> CaptionerInputs:
    """The frozen LaMP's query outputs for frozen-VQ features (B, N, C) with `lengths` (B,) real
    tokens, and (`with_tokens`) the features themselves, zeroed past each length."""
    queries = lamp_query_outputs(lamp_model, features, lengths)
    if not with_tokens:
        return CaptionerInputs(queries)
    real = torch.arange(features.shape[1], device=features.device)[None] < lengths[:, None]
    return CaptionerInputs(queries, features * real[..., None], lengths)


@torch.no_grad()
def lamp_query_outputs(lamp_model: LampModel, features: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """`LampModel.query_outputs` of the frozen LaMP (no gradients): the query tokens' final hidden
    states (B, Q, H) for frozen-VQ features (B, N, C) with `lengths` (B,) real tokens."""
    return lamp_model.query_outputs(features, lengths)


def is_trained_tensor(name: str) -> bool:
    """Is `name` one of the tensors a captioner trains and saves (projections, pad, LoRA)?"""
    return name.startswith(("projection.", "motion_projection.")) or name == "motion_padding" or ".lora_" in name


def lora_dropout_slots(model: nn.Module) -> list[tuple[nn.ModuleDict, str]]:
    """(peft's `lora_dropout` ModuleDict, adapter name) of every LoRA layer in `model`: where each
    layer keeps the dropout applied to its input."""
    return [
        (module.lora_dropout, adapter)
        for module in model.modules()
        if isinstance(getattr(module, "lora_dropout", None), nn.ModuleDict)
        for adapter in module.lora_dropout
    ]


# Config fields of HF causal LMs that change the logits after the output projection (Gemma-2's
# soft-capping, Cohere's and Granite's scales): those LMs' losses go through their own forward.
LOGIT_TRANSFORMS = ("final_logit_softcapping", "logit_scale", "logits_scaling")


def head_is_linear(llm: nn.Module) -> bool:
    """Whether `llm`'s logits are its output embeddings applied to its decoder's last hidden states."""
    try:
        decoder, head = llm.get_decoder(), llm.get_output_embeddings()
    except (AttributeError, NotImplementedError):
        return False
    config = getattr(llm, "config", None)
    transformed = any(getattr(config, name, None) not in (None, 1, 1.0) for name in LOGIT_TRANSFORMS)
    return isinstance(decoder, nn.Module) and decoder is not llm and isinstance(head, nn.Linear) and not transformed


def motion_projector(width: int, embedding_width: int, layers: int) -> nn.Sequential:
    """LayerNorm, then `layers` Linear layers with GELU between them; the hidden width is the LLM's."""
    modules: list[nn.Module] = [nn.LayerNorm(width), nn.Linear(width, embedding_width)]
    for _ in range(layers - 1):
        modules += [nn.GELU(), nn.Linear(embedding_width, embedding_width)]
    return nn.Sequential(*modules)


class Captioner(nn.Module):
    """Projection + LoRA-adapted causal LM. Build with `Captioner(config, llm, tokenizer)` from a
    loaded LLM (see `build_captioner`); `lamp` (optional, frozen) lets `caption` take VQ features."""

    def __init__(
        self, config: M2TConfig, llm: nn.Module, tokenizer: PreTrainedTokenizerBase, lamp: nn.Module | None = None
    ):
        super().__init__()
        from peft import LoraConfig, get_peft_model

        self.config = config
        self.tokenizer = tokenizer
        embedding_width = llm.get_input_embeddings().embedding_dim
        self.projection = nn.Linear(config.query_dim, embedding_width)
        if config.reads_motion_tokens:
            self.motion_projection = motion_projector(
                config.motion_dim, embedding_width, config.motion_projector_layers
            )
            # stands in for the windows past a clip's end, so that every prefix has one length
            self.motion_padding = nn.Parameter(torch.zeros(embedding_width))
        lora = LoraConfig(
            r=config.lora_rank,
            lora_alpha=config.lora_alpha,
            lora_dropout=config.lora_dropout,
            target_modules=list(config.lora_targets),
            bias="none",
            task_type="CAUSAL_LM",
        )
        try:
            self.llm = get_peft_model(llm, lora)
        except ValueError as error:  # e.g. no module called q_proj in this architecture
            raise ValueError(f"cannot put LoRA on {list(config.lora_targets)} of this LLM: {error}") from None
        # peft's LoRA dropout is torch's; ours draws the same Bernoulli mask for less on the CPU
        # (backend/models/dropout.py; benchmarks/bench_m2t_train_step.py measures the step)
        for masks, adapter in lora_dropout_slots(self.llm):
            if isinstance(masks[adapter], nn.Dropout):
                masks[adapter] = Dropout(masks[adapter].p)
        for name, param in self.named_parameters():
            param.requires_grad_(is_trained_tensor(name))
        self._trained = tuple(name for name, param in self.named_parameters() if param.requires_grad)
        self._head_is_linear = head_is_linear(llm)
        self.lamp = lamp
        if lamp is not None:
            lamp.eval()
            for param in lamp.parameters():
                param.requires_grad_(False)

    # -- what is trained and saved ---------------------------------------------------------
    @property
    def trained_parameter_names(self) -> tuple[str, ...]:
        return self._trained

    def train(self, mode: bool = True) -> "Captioner":
        super().train(mode)
        if self.lamp is not None:
            self.lamp.eval()  # frozen: no dropout there, ever
        return self

    def state_dict(
        self, *args, destination: dict[str, Any] | None = None, prefix: str = "", keep_vars: bool = False
    ) -> dict[str, Any]:
        """Only the trained tensors (projection + LoRA): the base LLM and LaMP are referenced, not saved."""
        full = super().state_dict(*args, destination=None, prefix=prefix, keep_vars=keep_vars)
        kept = OrderedDict((k, v) for k, v in full.items() if k[len(prefix) :] in self._trained)
        if destination is not None:
            destination.update(kept)
            return destination
        return kept

    def load_state_dict(
        self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
    ) -> _IncompatibleKeys:
        expected, given = set(self._trained), set(state_dict)
        missing, unexpected = sorted(expected - given), sorted(given - expected)
        if strict and (missing or unexpected):
            raise ValueError(
                f"captioner weights do not match this model: missing {missing[:3]}"
                f"{' ...' if len(missing) > 3 else ''}, unexpected {unexpected[:3]}"
                f"{' ...' if len(unexpected) > 3 else ''} (another LLM or LoRA setting?)"
            )
        for name in expected & given:
            current = self.get_parameter(name)
            if tuple(state_dict[name].shape) != tuple(current.shape):
                raise ValueError(
                    f"captioner weight {name} has shape {tuple(state_dict[name].shape)}, "
                    f"this model expects {tuple(current.shape)} (another LLM?)"
                )
        result = super().load_state_dict({k: state_dict[k] for k in expected & given}, strict=False, assign=assign)
        return result

    # -- the model ---------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.projection.weight.device

    def prefix(self, inputs: CaptionerInputs | torch.Tensor) -> torch.Tensor:
        """CaptionerInputs (or (B, Q, H) query outputs alone) -> (B, P, E) soft prefix tokens:
        P = Q, plus `motion_prefix_tokens` for a captioner that reads the VQ tokens."""
        inputs = as_captioner_inputs(inputs)
        queries = inputs.queries
        if queries.shape[2] != self.config.query_dim:
            raise ValueError(
                f"query outputs must be (batch, queries, {self.config.query_dim}); got {tuple(queries.shape)}"
            )
        dtype = self.projection.weight.dtype
        prefix = self.projection(queries.to(self.device, dtype))
        if not self.config.reads_motion_tokens:
            return prefix
        return torch.cat([prefix, self._motion_prefix(inputs, dtype)], dim=1)

    def _motion_prefix(self, inputs: CaptionerInputs, dtype: torch.dtype) -> torch.Tensor:
        """(B, ceil(N_max / k), E): each window of k real VQ tokens averaged and projected; the pad past
        a clip's end. Each row depends on its own clip only."""
        config = self.config
        if inputs.tokens is None:
            raise ValueError(
                "this captioner reads the VQ encoder's tokens as well as the query outputs: pass "
                "CaptionerInputs with tokens (backend.models.m2t.captioner_inputs)"
            )
        tokens, lengths = inputs.tokens.to(self.device, dtype), inputs.lengths.to(self.device)
        batch, count, width = tokens.shape
        if width != config.motion_dim or count > config.max_motion_tokens or int(lengths.max()) > count:
            raise ValueError(
                f"VQ tokens must be (batch, at most {config.max_motion_tokens}, {config.motion_dim}) "
                f"with lengths within them; got {tuple(tokens.shape)}, longest {int(lengths.max())}"
            )
        stride, windows = config.motion_token_stride, config.motion_prefix_tokens
        real = torch.arange(count, device=self.device)[None] < lengths[:, None]
        tokens = nn.functional.pad(tokens * real[..., None], (0, 0, 0, windows * stride - count))
        sums = tokens.view(batch, windows, stride, width).sum(dim=2)
        starts = torch.arange(windows, device=self.device)[None] * stride
        in_window = (lengths[:, None] - starts).clamp(min=0, max=stride)  # (B, windows) real tokens
        means = sums / in_window.clamp(min=1)[..., None].to(dtype)
        projected = self.motion_projection(means)
        return torch.where((in_window > 0)[..., None], projected, self.motion_padding.to(projected.dtype))

    def tokenize_targets(self, captions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Captions -> (B, T) token ids of caption + EOS (truncated to max_caption_tokens, the EOS
        kept) and (B, T) real-token mask; right-padded with the pad token."""
        eos, pad = self.tokenizer.eos_token_id, self.tokenizer.pad_token_id
        limit = self.config.max_caption_tokens
        rows = [
            self.tokenizer(text.strip(), add_special_tokens=False)["input_ids"][: limit - 1] + [eos]
            for text in captions
        ]
        length = max(len(row) for row in rows)
        ids = torch.full((len(rows), length), pad, dtype=torch.long)
        mask = torch.zeros(len(rows), length, dtype=torch.bool)
        for i, row in enumerate(rows):
            ids[i, : len(row)] = torch.tensor(row)
            mask[i, : len(row)] = True
        return ids, mask

    def forward(
        self, inputs: CaptionerInputs | torch.Tensor, captions: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The training loss (through forward, so that DDP synchronises the gradients): see `loss`."""
        return self.loss(inputs, captions)

    def loss(
        self, inputs: CaptionerInputs | torch.Tensor, captions: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean next-token cross-entropy over the caption + EOS tokens; returns (loss, token accuracy)."""
        inputs = as_captioner_inputs(inputs)
        if len(captions) != len(inputs):
            raise ValueError(f"{len(inputs)} motions but {len(captions)} captions")
        prefix = self.prefix(inputs)  # (B, P, E)
        ids, mask = self.tokenize_targets(captions)
        ids, mask = ids.to(self.device), mask.to(self.device)
        tokens = self.llm.get_input_embeddings()(ids)  # (B, T, E)
        embeds = torch.cat([prefix, tokens.to(prefix.dtype)], dim=1)
        attention = torch.cat([torch.ones(prefix.shape[:2], dtype=torch.long, device=self.device), mask.long()], 1)
        # Position P - 1 + t predicts caption token t. Only the positions whose next token is a real
        # caption token go through the vocabulary projection, gathered into one (R, E) matrix: the
        # prefix and the padding would cost (B, P + T, V) logits for no target, and a slice of
        # the sequence makes the projection a batched product (on the CPU about a tenth of a
        # SmolLM2 step for the head alone). LLMs that transform their logits after the head take HF's path.
        targets = ids[mask]  # (R,)
        first = prefix.shape[1] - 1
        if self._head_is_linear:
            hidden = self.llm.get_base_model().get_decoder()(inputs_embeds=embeds, attention_mask=attention)
            states = hidden.last_hidden_state[:, first:-1][mask]  # (R, E)
            predicted = self.llm.get_output_embeddings()(states).float()  # (R, V)
        else:
            logits = self.llm(inputs_embeds=embeds, attention_mask=attention, logits_to_keep=ids.shape[1] + 1).logits
            predicted = logits[:, :-1][mask].float()
        loss = nn.functional.cross_entropy(predicted, targets)
        accuracy = (predicted.argmax(-1) == targets).float().mean().detach()
        return loss, accuracy

    @torch.no_grad()
    def caption(
        self,
        inputs: CaptionerInputs | torch.Tensor | None = None,
        *,
        features: torch.Tensor | None = None,
        lengths: torch.Tensor | None = None,
        beams: int | None = None,
        max_new_tokens: int | None = None,
        rerank: bool | None = None,
    ) -> list[str]:
        """Captions of a batch of motions: CaptionerInputs (or LaMP query outputs (B, Q, H) for a
        captioner that reads only those), or frozen-VQ features (B, N, C) with token `lengths` (B,)
        when built with a LaMP model. beams 1 = greedy; default the config's. `rerank` (default the
        config's) picks with LaMP, when there is a LaMP model, among the beams and the config's
        `rerank_samples` sampled captions."""
        inputs = self._inputs(inputs, features, lengths)
        beams = self.config.beams if beams is None else int(beams)
        candidates = self.caption_candidates(inputs, beams=beams, max_new_tokens=max_new_tokens)
        rerank = self.config.rerank if rerank is None else bool(rerank)
        if rerank and beams > 1 and self.lamp is not None:
            return rerank_by_lamp(self.lamp, inputs, self.with_samples(inputs, candidates, max_new_tokens))
        return [options[0] for options in candidates]

    @torch.no_grad()
    def caption_candidates(
        self,
        inputs: CaptionerInputs | torch.Tensor | None = None,
        *,
        features: torch.Tensor | None = None,
        lengths: torch.Tensor | None = None,
        beams: int | None = None,
        max_new_tokens: int | None = None,
    ) -> list[list[str]]:
        """Every finished beam per motion, most likely first: B lists of `beams` captions (greedy: one)."""
        inputs = self._inputs(inputs, features, lengths)
        beams = self.config.beams if beams is None else int(beams)
        max_new_tokens = self.config.max_new_tokens if max_new_tokens is None else int(max_new_tokens)
        if beams < 1 or max_new_tokens < 1:
            raise ValueError(f"beams and max_new_tokens must be >= 1; got {beams} and {max_new_tokens}")
        was_training = self.training
        self.eval()
        try:
            prefix = self.prefix(inputs)
            attention = torch.ones(prefix.shape[:2], dtype=torch.long, device=self.device)
            out = self.llm.generate(
                inputs_embeds=prefix,
                attention_mask=attention,
                max_new_tokens=max_new_tokens,
                num_beams=beams,
                num_return_sequences=beams,
                do_sample=False,
                eos_token_id=self.tokenizer.eos_token_id,
                pad_token_id=self.tokenizer.pad_token_id,
                early_stopping=True if beams > 1 else False,
            )
        finally:
            self.train(was_training)
        # generate(inputs_embeds=...) returns only the new tokens, `beams` rows per motion
        texts = [" ".join(text.split()) for text in self.tokenizer.batch_decode(out, skip_special_tokens=True)]
        return [texts[row : row + beams] for row in range(0, len(texts), beams)]

    def with_samples(
        self,
        inputs: CaptionerInputs | torch.Tensor,
        candidates: Sequence[Sequence[str]],
        max_new_tokens: int | None = None,
    ) -> list[list[str]]:
        """LaMP's candidates: each motion's `candidates` (its beams) followed by the config's
        `rerank_samples` sampled captions (none when it is 0)."""
        if not self.config.rerank_samples:
            return [list(options) for options in candidates]
        sampled = self.sample_captions(inputs, self.config.rerank_samples, max_new_tokens=max_new_tokens)
        return [list(options) + drawn for options, drawn in zip(candidates, sampled)]

    @torch.no_grad()
    def sample_captions(
        self,
        inputs: CaptionerInputs | torch.Tensor,
        count: int,
        *,
        temperature: float | None = None,
        seed: int | None = None,
        max_new_tokens: int | None = None,
    ) -> list[list[str]]:
        """`count` captions sampled per motion at `temperature` (default the config's): B lists.
        Sample k of each motion is drawn with the generator seeded `seed + k` (default the config's
        `sample_seed`), whatever else is in the batch."""
        inputs = as_captioner_inputs(inputs)
        temperature = self.config.sample_temperature if temperature is None else float(temperature)
        seed = self.config.sample_seed if seed is None else int(seed)
        max_new_tokens = self.config.max_new_tokens if max_new_tokens is None else int(max_new_tokens)
        if count < 1 or max_new_tokens < 1 or not temperature > 0:
            raise ValueError(
                f"count and max_new_tokens must be >= 1 and temperature > 0; got {count}, "
                f"{max_new_tokens} and {temperature}"
            )
        from transformers import LogitsProcessorList

        was_training = self.training
        self.eval()
        try:
            prefix = self.prefix(inputs).repeat_interleave(count, dim=0)
            attention = torch.ones(prefix.shape[:2], dtype=torch.long, device=self.device)
            seeds = [seed + k for _ in range(len(inputs)) for k in range(count)]
            # greedy decoding of Gumbel-perturbed log-probabilities is sampling (GumbelMaxSampling)
            out = self.llm.generate(
                inputs_embeds=prefix,
                attention_mask=attention,
                max_new_tokens=max_new_tokens,
                num_beams=1,
                do_sample=False,
                logits_processor=LogitsProcessorList([GumbelMaxSampling(temperature, seeds)]),
                eos_token_id=self.tokenizer.eos_token_id,
                pad_token_id=self.tokenizer.pad_token_id,
            )
        finally:
            self.train(was_training)
        texts = [" ".join(text.split()) for text in self.tokenizer.batch_decode(out, skip_special_tokens=True)]
        return [texts[row : row + count] for row in range(0, len(texts), count)]

    def _inputs(
        self,
        inputs: CaptionerInputs | torch.Tensor | None,
        features: torch.Tensor | None,
        lengths: torch.Tensor | None,
    ) -> CaptionerInputs:
        if inputs is not None:
            return as_captioner_inputs(inputs)
        if features is None or lengths is None:
            raise ValueError("caption needs CaptionerInputs (or query outputs), or features and lengths")
        if self.lamp is None:
            raise ValueError("this captioner has no LaMP model: pass CaptionerInputs")
        return captioner_inputs(
            self.lamp, features.to(self.device), lengths.to(self.device), with_tokens=self.config.reads_motion_tokens
        )


class GumbelMaxSampling:
    """A logits processor that makes greedy decoding draw from softmax(logits / temperature): the
    argmax of log-probabilities plus independent Gumbel(0, 1) noise is such a draw (the Gumbel-max
    trick). Row r takes its noise from a generator of its own, seeded `seeds[r]`, so a row's tokens
    depend on its own prefix only; transformers' own sampling draws every row from one global stream."""

    def __init__(self, temperature: float, seeds: Sequence[int]):
        self.temperature = float(temperature)
        self.generators = [torch.Generator().manual_seed(int(seed)) for seed in seeds]

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if scores.shape[0] != len(self.generators):
            raise ValueError(f"{scores.shape[0]} rows of logits for {len(self.generators)} seeds")
        uniform = torch.stack([torch.rand(scores.shape[1], generator=g, dtype=torch.float64) for g in self.generators])
        tiny = torch.finfo(torch.float64).tiny
        gumbel = -torch.log(-torch.log(uniform.clamp(min=tiny, max=1.0 - 1e-16)))
        # float64 on the CPU: some accelerators (MPS) have no float64, and every device then draws alike
        log_probs = torch.log_softmax(scores.detach().to("cpu", torch.float64) / self.temperature, dim=-1)
        return (log_probs + gumbel).to(scores.device, scores.dtype)


@torch.no_grad()
def rerank_by_lamp(
    lamp: LampModel, inputs: CaptionerInputs | torch.Tensor, candidates: Sequence[Sequence[str]]
) -> list[str]:
    """Per motion, the candidate caption whose LaMP text embedding is most similar to the motion's
    (max over its query embeddings, LaMP's retrieval score); ties keep the earlier (likelier) one.
    inputs: CaptionerInputs or query outputs (B, Q, H); candidates B lists of captions."""
    query_outputs = as_captioner_inputs(inputs).queries
    if len(candidates) != query_outputs.shape[0]:
        raise ValueError(f"{len(candidates)} candidate lists for {query_outputs.shape[0]} motions")
    reference = next(lamp.parameters())
    motion = lamp.motion_embedding_from_queries(query_outputs.to(device=reference.device, dtype=reference.dtype))
    flat = [text for options in candidates for text in options]
    text = lamp.encode_text(flat).to(motion.dtype)
    chosen, row = [], 0
    for index, options in enumerate(candidates):
        scores = max_over_queries_similarity(text[row : row + len(options)], motion[index : index + 1])[:, 0]
        chosen.append(options[int(scores.argmax())])
        row += len(options)
    return chosen


def build_captioner(
    config: M2TConfig, lamp_model: nn.Module | None = None, cache_dir: str | os.PathLike | None = None
) -> Captioner:
    """A fresh captioner (random projection, zero-effect LoRA) on the LLM `config.llm`."""
    llm, tokenizer = load_llm(config.llm, cache_dir)
    for param in llm.parameters():
        param.requires_grad_(False)
    return Captioner(config, llm, tokenizer, lamp=lamp_model)


def load_captioner(
    config: dict | M2TConfig,
    weights: str | os.PathLike,
    lamp_model: nn.Module | None = None,
    device: torch.device | str = "cpu",
    cache_dir: str | os.PathLike | None = None,
) -> Captioner:
    """A trained captioner: `config` (M2TConfig or its dict), `weights` a safetensors file with the
    projection and LoRA tensors, the base LLM from `config.llm`; in eval mode on `device`."""
    from safetensors.torch import load_file

    config = config if isinstance(config, M2TConfig) else M2TConfig.from_dict(config)
    weights = Path(weights)
    if not weights.is_file():
        raise ValueError(f"captioner weights not found: {weights}")
    if lamp_model is not None and lamp_model.bert_config.hidden_size != config.query_dim:
        raise ValueError(
            f"the LaMP model's query width {lamp_model.bert_config.hidden_size} differs from the "
            f"captioner's query_dim {config.query_dim}"
        )
    try:
        state = load_file(str(weights))
    except Exception as error:
        raise ValueError(f"{weights} cannot be read as safetensors: {error}") from None
    captioner = build_captioner(config, lamp_model, cache_dir)
    captioner.load_state_dict(state)
    return captioner.to(device).eval()
