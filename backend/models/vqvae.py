"""Motion VQ-VAE (LaMP Stage 1, T2M-GPT style).

A 1D convolutional encoder turns a normalised feature sequence (B, T, D) into one latent vector per
four frames, a single codebook quantises each latent to its nearest code, and a mirrored decoder
turns the codes back into features (B, T, D).

- ResNet1D blocks with dilations 9, 3, 1 at every resolution; x4 downsampling by two stride-2
  convolutions; upsampling by nearest-neighbour repetition followed by a convolution.
- Codebook learned by exponential moving averages (no gradient) with a reset of dead codes (EMA
  count < 1) to random encoder outputs of the batch; straight-through gradient to the encoder.
- Loss (LaMP eqs. 6-7): SmoothL1(features) + alpha * SmoothL1(root-relative joint positions, feature
  dims 4 : 4 + (J-1)*3) + beta * commitment.
- Length masks: padded frames are zeroed after every layer, so a clip encodes to exactly what it
  encodes to alone, and padded frames never reach the loss or the codebook statistics.

Shapes: B batch, T frames (a multiple of `downsample`), N = T / downsample tokens, D feature dims,
C code dims, K codes, W width.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from collections.abc import Callable


@dataclass(frozen=True)
class VQVAEConfig:
    input_dim: int = 263  # feature dims of the skeleton: 263 (t2m) or 251 (kit)
    num_joints: int = 22  # sets the position slice of the loss: dims 4 : 4 + (J-1)*3
    num_codes: int = 512
    code_dim: int = 512
    width: int = 512
    depth: int = 3  # ResNet1D blocks per resolution
    dilation_growth: int = 3  # dilations 9, 3, 1 for depth 3
    down_layers: int = 2  # stride-2 convolutions: x4 temporal downsampling
    ema_decay: float = 0.99
    dead_code_threshold: float = 1.0  # codes whose EMA count falls below this are reset
    position_weight: float = 0.5  # alpha
    commit_weight: float = 0.02  # beta

    @property
    def downsample(self) -> int:
        return 2**self.down_layers

    def tokens_for_frames(self, frames: int) -> int:
        """Code tokens of a clip of `frames` frames (a partial last window still makes a token)."""
        return -(-int(frames) // self.downsample)

    @property
    def dilations(self) -> tuple[int, ...]:
        return tuple(self.dilation_growth**i for i in reversed(range(self.depth)))

    @property
    def position_slice(self) -> slice:
        return slice(4, 4 + (self.num_joints - 1) * 3)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "VQVAEConfig":
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown VQVAEConfig fields: {unknown}")
        return cls(**values)


class VQVAEOutput(NamedTuple):
    reconstruction: torch.Tensor  # (B, T, D)
    loss: torch.Tensor  # scalar: the training objective
    recon_loss: torch.Tensor
    position_loss: torch.Tensor
    commit_loss: torch.Tensor
    perplexity: torch.Tensor  # of the batch's code assignments (valid tokens only)
    indices: torch.Tensor  # (B, N) long; -1 at padded tokens
    num_reset: torch.Tensor  # dead codes reset in this step (0 outside training)


def _resolution_mask(frame_mask: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, T) bool frame mask -> (B, 1, T // factor) float mask: a position is valid if it covers
    at least one valid frame."""
    lengths = frame_mask.sum(dim=1)
    steps = frame_mask.shape[1] // factor
    valid = torch.arange(steps, device=frame_mask.device)[None, :] * factor < lengths[:, None]
    return valid[:, None, :].to(torch.float32)


class ResBlock1D(nn.Module):
    """x + conv1x1(relu(dilated conv3(relu(x)))), masked so padding stays zero."""

    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.dilated = nn.Conv1d(width, width, 3, padding=dilation, dilation=dilation)
        self.pointwise = nn.Conv1d(width, width, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.dilated(F.relu(x)) * mask
        h = self.pointwise(F.relu(h))
        return (x + h) * mask


class ResNet1D(nn.Module):
    def __init__(self, width: int, dilations: tuple[int, ...]):
        super().__init__()
        self.blocks = nn.ModuleList(ResBlock1D(width, d) for d in dilations)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, mask)
        return x


class Encoder(nn.Module):
    """(B, D, T) -> (B, C, T / 4)."""

    def __init__(self, config: VQVAEConfig):
        super().__init__()
        w = config.width
        self.stem = nn.Conv1d(config.input_dim, w, 3, padding=1)
        self.downs = nn.ModuleList(nn.Conv1d(w, w, 4, stride=2, padding=1) for _ in range(config.down_layers))
        self.resnets = nn.ModuleList(ResNet1D(w, config.dilations) for _ in range(config.down_layers))
        self.head = nn.Conv1d(w, config.code_dim, 3, padding=1)

    def forward(self, x: torch.Tensor, frame_mask: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.stem(x)) * _resolution_mask(frame_mask, 1)
        for level, (down, resnet) in enumerate(zip(self.downs, self.resnets), start=1):
            mask = _resolution_mask(frame_mask, 2**level)
            x = resnet(down(x) * mask, mask)
        return self.head(x) * mask


class Decoder(nn.Module):
    """(B, C, N) -> (B, D, N * 4)."""

    def __init__(self, config: VQVAEConfig):
        super().__init__()
        w = config.width
        self.stem = nn.Conv1d(config.code_dim, w, 3, padding=1)
        self.resnets = nn.ModuleList(ResNet1D(w, config.dilations) for _ in range(config.down_layers))
        self.ups = nn.ModuleList(nn.Conv1d(w, w, 3, padding=1) for _ in range(config.down_layers))
        self.post = nn.Conv1d(w, w, 3, padding=1)
        self.head = nn.Conv1d(w, config.input_dim, 3, padding=1)
        self.down_layers = config.down_layers

    def forward(self, z: torch.Tensor, frame_mask: torch.Tensor) -> torch.Tensor:
        factor = 2**self.down_layers
        mask = _resolution_mask(frame_mask, factor)
        x = F.relu(self.stem(z)) * mask
        for resnet, up in zip(self.resnets, self.ups):
            x = resnet(x, mask)
            factor //= 2
            mask = _resolution_mask(frame_mask, factor)
            x = up(F.interpolate(x, scale_factor=2, mode="nearest")) * mask
        x = F.relu(self.post(x)) * mask
        return self.head(x) * mask


def _all_reduce_sum(tensor: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(tensor)
    return tensor


def _broadcast_from_rank0(*tensors: torch.Tensor) -> None:
    if dist.is_available() and dist.is_initialized():
        for tensor in tensors:
            dist.broadcast(tensor, src=0)


class EMACodebook(nn.Module):
    """K codes of C dims learned by EMA of their assigned latents; dead codes reset to latents.

    Under torch.distributed the assignment statistics are summed over ranks and rank 0's resets are
    broadcast, so every rank keeps the same codebook.
    """

    def __init__(self, num_codes: int, code_dim: int, decay: float, dead_threshold: float):
        super().__init__()
        self.decay = decay
        self.dead_threshold = dead_threshold
        self.register_buffer("codebook", torch.zeros(num_codes, code_dim))
        self.register_buffer("ema_count", torch.zeros(num_codes))
        self.register_buffer("ema_sum", torch.zeros(num_codes, code_dim))
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool))

    @property
    def num_codes(self) -> int:
        return self.codebook.shape[0]

    def nearest(self, latents: torch.Tensor) -> torch.Tensor:
        """(M, C) -> (M,) index of the nearest code (squared Euclidean distance)."""
        codebook = self.codebook.to(latents.dtype)
        distances = latents.pow(2).sum(1, keepdim=True) - 2 * latents @ codebook.t() + codebook.pow(2).sum(1)[None, :]
        return distances.argmin(dim=1)

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        return F.embedding(indices, self.codebook)

    def _random_latents(self, latents: torch.Tensor, count: int) -> torch.Tensor:
        """`count` rows drawn from `latents` (M, C); repeated with small noise when M < count."""
        if latents.shape[0] < count:
            repeats = math.ceil(count / latents.shape[0])
            noise_scale = 0.01 / math.sqrt(latents.shape[1])
            latents = latents.repeat(repeats, 1)
            latents = latents + torch.randn_like(latents) * noise_scale
        return latents[torch.randperm(latents.shape[0], device=latents.device)[:count]]

    @torch.no_grad()
    def initialize(self, latents: torch.Tensor) -> None:
        """Start from data: the codes are random encoder outputs (M, C) of the first batch."""
        start = self._random_latents(latents.float(), self.num_codes)
        _broadcast_from_rank0(start)
        self.codebook.copy_(start)
        self.ema_sum.copy_(start)
        self.ema_count.fill_(1.0)
        self.initialized.fill_(True)

    @torch.no_grad()
    def update(self, latents: torch.Tensor, indices: torch.Tensor) -> int:
        """EMA update from the valid latents (M, C) and their codes (M,); returns codes reset."""
        latents = latents.float()
        one_hot = F.one_hot(indices, self.num_codes).to(latents.dtype)  # (M, K)
        count = _all_reduce_sum(one_hot.sum(0))
        total = _all_reduce_sum(one_hot.t() @ latents)
        self.ema_count.mul_(self.decay).add_(count, alpha=1 - self.decay)
        self.ema_sum.mul_(self.decay).add_(total, alpha=1 - self.decay)

        dead = self.ema_count < self.dead_threshold
        num_dead = int(dead.sum())
        if num_dead:
            replacement = self._random_latents(latents, num_dead)
            self.ema_sum[dead] = replacement
            self.ema_count[dead] = 1.0
        self.codebook.copy_(self.ema_sum / self.ema_count[:, None])
        if num_dead:
            # Resets are drawn from rank 0's latents; every rank takes them.
            _broadcast_from_rank0(self.codebook, self.ema_sum, self.ema_count)
        return num_dead


def perplexity_from_counts(counts: torch.Tensor) -> torch.Tensor:
    """exp(entropy) of the code distribution given by `counts` (K,)."""
    probs = counts / counts.sum().clamp(min=1)
    return torch.exp(-(probs * torch.log(probs.clamp(min=1e-10))).sum())


class VQVAE(nn.Module):
    def __init__(self, config: VQVAEConfig):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.quantizer = EMACodebook(config.num_codes, config.code_dim, config.ema_decay, config.dead_code_threshold)
        self.decoder = Decoder(config)

    # -- helpers -----------------------------------------------------------------------------
    def _check_motion(self, motion: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        if motion.ndim != 3 or motion.shape[2] != self.config.input_dim:
            raise ValueError(f"motion must be (batch, frames, {self.config.input_dim}); got {tuple(motion.shape)}")
        if motion.shape[1] % self.config.downsample:
            raise ValueError(
                f"frames ({motion.shape[1]}) must be a multiple of {self.config.downsample}; crop or pad the clip"
            )
        if mask is None:
            return torch.ones(motion.shape[:2], dtype=torch.bool, device=motion.device)
        if mask.shape != motion.shape[:2]:
            raise ValueError(f"mask must be (batch, frames) = {tuple(motion.shape[:2])}; got {tuple(mask.shape)}")
        return mask.bool()

    def _token_mask(self, frame_mask: torch.Tensor) -> torch.Tensor:
        return _resolution_mask(frame_mask, self.config.downsample)[:, 0].bool()  # (B, N)

    def _quantize(self, latents: torch.Tensor, token_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C, N) -> (B, N) indices (-1 at padding), (B, C, N) quantised latents."""
        flat = latents.permute(0, 2, 1)[token_mask]  # (M, C) valid latents only
        indices = torch.full(token_mask.shape, -1, dtype=torch.long, device=latents.device)
        if flat.shape[0]:
            indices[token_mask] = self.quantizer.nearest(flat.float())
        quantized = self.quantizer.lookup(indices.clamp(min=0)).permute(0, 2, 1).to(latents.dtype)
        return indices, quantized * token_mask[:, None, :]

    # -- public API --------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, motion: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """motion (B, T, D), mask (B, T) bool -> indices (B, N) long (-1 at padded tokens),
        pre-quantisation latents (B, N, C)."""
        frame_mask = self._check_motion(motion, mask)
        x = motion * frame_mask[..., None]
        latents = self.encoder(x.permute(0, 2, 1), frame_mask)
        indices, _ = self._quantize(latents, self._token_mask(frame_mask))
        return indices, latents.permute(0, 2, 1)

    @torch.no_grad()
    def decode(self, indices: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """indices (B, N) long, lengths (B,) valid codes per row (default: all) -> motion
        (B, N * 4, D); frames after 4 * lengths are zero."""
        if indices.ndim != 2:
            raise ValueError(f"indices must be (batch, tokens); got {tuple(indices.shape)}")
        batch, tokens = indices.shape
        if lengths is None:
            lengths = torch.full((batch,), tokens, device=indices.device)
        token_mask = torch.arange(tokens, device=indices.device)[None, :] < lengths.to(indices.device)[:, None]
        valid = indices[token_mask]
        if valid.numel() and (valid.min() < 0 or valid.max() >= self.config.num_codes):
            raise ValueError(
                f"code indices must lie in [0, {self.config.num_codes}); got {int(valid.min())}..{int(valid.max())}"
            )
        frame_mask = token_mask.repeat_interleave(self.config.downsample, dim=1)
        quantized = self.quantizer.lookup(indices.clamp(0, self.config.num_codes - 1)).permute(0, 2, 1)
        quantized = quantized * token_mask[:, None, :]
        return self.decoder(quantized, frame_mask).permute(0, 2, 1)

    def forward(self, motion: torch.Tensor, mask: torch.Tensor | None = None) -> VQVAEOutput:
        """Reconstruct motion (B, T, D) through the codebook; in training mode also updates it."""
        frame_mask = self._check_motion(motion, mask)
        token_mask = self._token_mask(frame_mask)
        x = motion * frame_mask[..., None]
        latents = self.encoder(x.permute(0, 2, 1), frame_mask)  # (B, C, N)

        valid_latents = latents.permute(0, 2, 1)[token_mask].detach()
        num_reset = torch.zeros((), dtype=torch.long)
        if self.training:
            if not bool(self.quantizer.initialized):
                self.quantizer.initialize(valid_latents)
            indices, quantized = self._quantize(latents, token_mask)
            num_reset = torch.tensor(self.quantizer.update(valid_latents, indices[token_mask]))
        else:
            indices, quantized = self._quantize(latents, token_mask)

        counts = torch.bincount(indices[token_mask], minlength=self.config.num_codes).float()
        perplexity = perplexity_from_counts(_all_reduce_sum(counts) if self.training else counts)

        # Commitment pulls the encoder towards its (fixed) codes; straight-through to the encoder.
        tokens = token_mask.sum().clamp(min=1) * latents.shape[1]
        commit_loss = ((latents.float() - quantized.detach().float()).pow(2) * token_mask[:, None, :]).sum() / tokens
        quantized = latents + (quantized - latents).detach()

        reconstruction = self.decoder(quantized, frame_mask).permute(0, 2, 1)  # (B, T, D)
        recon_loss = masked_smooth_l1(reconstruction, motion, frame_mask)
        pos = self.config.position_slice
        position_loss = masked_smooth_l1(reconstruction[..., pos], motion[..., pos], frame_mask)
        loss = recon_loss + self.config.position_weight * position_loss + self.config.commit_weight * commit_loss
        return VQVAEOutput(reconstruction, loss, recon_loss, position_loss, commit_loss, perplexity, indices, num_reset)


def masked_smooth_l1(prediction: torch.Tensor, target: torch.Tensor, frame_mask: torch.Tensor) -> torch.Tensor:
    """Mean SmoothL1 over the valid frames (B, T) of (B, T, D) tensors."""
    per_element = F.smooth_l1_loss(prediction.float(), target.float(), reduction="none")
    valid = frame_mask[..., None].to(per_element.dtype)
    return (per_element * valid).sum() / (valid.sum() * prediction.shape[-1]).clamp(min=1)


def frozen_part_sha256(state: dict[str, torch.Tensor]) -> str:
    """One hash of the encoder and codebook tensors of a VQVAE state dict: what the later stages
    depend on. Decoder refinement must leave it unchanged; bundles check it."""
    digest = hashlib.sha256()
    for name in sorted(state):
        if name.startswith(("encoder.", "quantizer.codebook")):
            digest.update(name.encode())
            digest.update(state[name].detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def stand_in_problem(
    recorded_sha256: str, weights_sha256: str, refines: dict | None, load_state: Callable[[], dict[str, torch.Tensor]]
) -> str | None:
    """Why a VQ run (its weights' SHA-256, its config's `refines` record, `load_state()` giving its
    state dict) cannot stand in for the VQ weights `recorded_sha256` a later stage was trained on:
    "other weights", "no frozen hash" or "frozen part differs"; None when it can (the very weights,
    or a decoder refinement of them whose encoder and codebook are unchanged, so the same codes)."""
    if recorded_sha256 == weights_sha256:
        return None
    refines = refines or {}
    if recorded_sha256 != refines.get("weights_sha256"):
        return "other weights"
    expected = refines.get("frozen_sha256")
    if not isinstance(expected, str):
        return "no frozen hash"
    return None if frozen_part_sha256(load_state()) == expected else "frozen part differs"


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
