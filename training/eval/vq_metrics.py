"""Reconstruction metrics of a motion VQ-VAE on a split (default: test).

Every whole clip of the split (cut to a multiple of 4 frames) goes through encode -> decode.
- mpjpe_mm: MoMask's MPJPE: joints from the denormalised features (`joints_from_features`) of both
  the clip and its reconstruction, each frame's joints made relative to that frame's root, the mean
  joint distance per frame, averaged over all frames of all clips; in millimetres.
- global_mpjpe_mm: the same without the root alignment (root drift counts).
- recon_l1: mean absolute error of the normalised features (the space the model is trained in).
- codebook_usage: codes used at least once over the split / codebook size; perplexity: exp of the
  entropy of the split's code histogram.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from backend.models.vqvae import VQVAE, perplexity_from_counts
from backend.motion.features import joints_from_features
from backend.motion.normalize import Normalizer
from backend.motion.skeleton import Skeleton, get_skeleton


@dataclass(frozen=True)
class VQEvaluation:
    mpjpe_mm: float
    global_mpjpe_mm: float
    recon_l1: float
    codebook_usage: float
    perplexity: float
    codes_used: int
    num_codes: int
    clips: int
    frames: int
    split: str

    def to_json(self) -> dict:
        return asdict(self)

    def markdown(self) -> str:
        rows = [
            ("MPJPE, root-aligned (mm)", f"{self.mpjpe_mm:.2f}"),
            ("MPJPE, global (mm)", f"{self.global_mpjpe_mm:.2f}"),
            ("feature reconstruction L1 (normalised)", f"{self.recon_l1:.4f}"),
            ("codebook usage", f"{self.codebook_usage:.1%} ({self.codes_used} / {self.num_codes})"),
            ("perplexity", f"{self.perplexity:.1f}"),
            ("clips / frames", f"{self.clips} / {self.frames}"),
        ]
        lines = [f"| VQ-VAE on {self.split} | value |", "|---|---|"]
        lines += [f"| {name} | {value} |" for name, value in rows]
        return "\n".join(lines)


def per_frame_mpjpe(target: np.ndarray, prediction: np.ndarray, root_aligned: bool = True) -> np.ndarray:
    """(T, J, 3), (T, J, 3) -> (T,) mean joint distance per frame, optionally after subtracting
    each frame's root (joint 0) from both."""
    if target.shape != prediction.shape:
        raise ValueError(f"shape mismatch: target {target.shape}, prediction {prediction.shape}")
    if root_aligned:
        target = target - target[:, :1]
        prediction = prediction - prediction[:, :1]
    return np.linalg.norm(prediction - target, axis=-1).mean(axis=-1)


def millimetres_per_unit(skeleton: Skeleton) -> float:
    """t2m joints are in metres (x1000), kit joints already in millimetres (x1)."""
    return 1000.0 / skeleton.unit_scale


@torch.no_grad()
def evaluate_vq(
    model: VQVAE,
    clips: list[np.ndarray],
    normalizer: Normalizer,
    skeleton: str | Skeleton,
    *,
    device: torch.device | str = "cpu",
    batch_size: int = 32,
    split: str = "test",
) -> VQEvaluation:
    """Metrics over `clips`, a list of raw (not normalised) feature arrays (T_i, D)."""
    skeleton = get_skeleton(skeleton)
    unit = model.config.downsample
    clips = [np.asarray(c, dtype=np.float32)[: len(c) - len(c) % unit] for c in clips]
    clips = [c for c in clips if len(c)]
    if not clips:
        raise ValueError(f"no clip of the {split} split has at least {unit} frames")
    model.eval()
    counts = torch.zeros(model.config.num_codes, dtype=torch.float64)
    l1_sum = 0.0
    aligned_sum = 0.0
    global_sum = 0.0
    frames = 0
    order = sorted(range(len(clips)), key=lambda i: len(clips[i]))  # similar lengths share a batch
    for start in range(0, len(order), batch_size):
        batch_clips = [clips[i] for i in order[start : start + batch_size]]
        lengths = [len(c) for c in batch_clips]
        longest = max(lengths)
        motion = torch.zeros(len(batch_clips), longest, model.config.input_dim)
        mask = torch.zeros(len(batch_clips), longest, dtype=torch.bool)
        for row, clip in enumerate(batch_clips):
            motion[row, : len(clip)] = torch.from_numpy(np.asarray(normalizer.normalize(clip), dtype=np.float32))
            mask[row, : len(clip)] = True
        indices, _ = model.encode(motion.to(device), mask.to(device))
        token_lengths = torch.tensor([n // unit for n in lengths], device=device)
        reconstruction = model.decode(indices.clamp(min=0), token_lengths).float().cpu().numpy()
        valid_codes = indices[indices >= 0].cpu()
        counts += torch.bincount(valid_codes, minlength=model.config.num_codes).double()
        for row, clip in enumerate(batch_clips):
            n = len(clip)
            predicted = reconstruction[row, :n]
            l1_sum += float(np.abs(predicted - motion[row, :n].numpy()).sum())
            target_joints = joints_from_features(clip.astype(np.float64), skeleton)
            predicted_joints = joints_from_features(normalizer.denormalize(predicted.astype(np.float64)), skeleton)
            aligned_sum += float(per_frame_mpjpe(target_joints, predicted_joints, root_aligned=True).sum())
            global_sum += float(per_frame_mpjpe(target_joints, predicted_joints, root_aligned=False).sum())
            frames += n
    scale = millimetres_per_unit(skeleton)
    codes_used = int((counts > 0).sum())
    return VQEvaluation(
        mpjpe_mm=aligned_sum / frames * scale,
        global_mpjpe_mm=global_sum / frames * scale,
        recon_l1=l1_sum / (frames * model.config.input_dim),
        codebook_usage=codes_used / model.config.num_codes,
        perplexity=float(perplexity_from_counts(counts)),
        codes_used=codes_used,
        num_codes=model.config.num_codes,
        clips=len(clips),
        frames=frames,
        split=split,
    )
