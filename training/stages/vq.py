"""Stage 1: train the motion VQ-VAE on random windows of the training split.

    train_vq(VQRunRequest(data_dir, out_dir, preset="small", ...)) -> TrainResult
    train_vq(VQRunRequest(..., refine=TRAINED_RUN))  -> decoder refinement (below)

The run directory records the data folder, its skeleton and feature size, the preset, the model
config and the normalisation (mean.npy / std.npy copied from the data folder), so evaluation and
bundling need only the run.

Decoder refinement (`--refine RUN`): the encoder and the codebook of a finished run stay exactly as
they are (so every model trained on its codes, LaMP's frozen motion encoder and T2M's tokens, stays
valid) and only the decoder trains further on the same windows. A short Stage 1 schedule followed by
a refinement gives the later stages their codes early and the bundle a sharper decoder. The
refinement adds the feet's world-space velocity error (training.foot_velocity) to the feature losses
in the small and session presets: the feature losses alone leave decoded feet gliding at several
times the data's planted-foot speed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from backend.files import sha256_file
from backend.models.vqvae import (
    VQVAE,
    VQVAEConfig,
    VQVAEOutput,
    frozen_part_sha256,
    masked_smooth_l1,
    perplexity_from_counts,
)
from backend.motion.normalize import Normalizer
from backend.motion.skeleton import Skeleton
from training.data import HumanML3DReader, MotionWindowDataset, collate_motion
from training.foot_velocity import foot_velocity_loss
from training.infra import (
    DistContext,
    RunDirectory,
    TrainConfig,
    Trainer,
    TrainResult,
    choose_preset,
    init_distributed,
    override_preset,
    resolve_device,
    seed_everything,
    shutdown_distributed,
    use_deterministic_algorithms,
)
from training.stages.common import MEAN_FILE, STD_FILE, is_bundle, open_run, prepare_run, run_normalizer, trained_state

STAGE = "vq"
FEATURE_BIAS = 5.0
# The VQ-VAE learns from every clip of at least 4 tokens, not only those the text stages keep
# (t2m: >= 40 frames): a short clip is a whole window of its own, padded.
MIN_CLIP_FRAMES = 16  # the anchors divide Std of the root and foot-contact dims by 5


@dataclass(frozen=True)
class VQPreset:
    """Model sizes and training settings; the skeleton supplies the input size."""

    name: str
    num_codes: int
    code_dim: int
    width: int
    depth: int
    down_layers: int
    window: int  # frames per training window (a multiple of 4)
    train: TrainConfig
    position_weight: float = 0.5
    commit_weight: float = 0.02
    refine_steps: int = 1500  # decoder refinement: steps of the same schedule shape
    # Decoder refinement only: weight of the feet's world-space velocity error in m/s
    # (training.foot_velocity), which the feature losses leave to glide.
    refine_foot_velocity_weight: float = 0.0

    def model_config(self, input_dim: int, num_joints: int) -> VQVAEConfig:
        return VQVAEConfig(
            input_dim=input_dim,
            num_joints=num_joints,
            num_codes=self.num_codes,
            code_dim=self.code_dim,
            width=self.width,
            depth=self.depth,
            down_layers=self.down_layers,
            position_weight=self.position_weight,
            commit_weight=self.commit_weight,
        )


PRESETS: dict[str, VQPreset] = {
    # CPU-sized for the embedded corpus: 4,500 steps in about 17 minutes on 2 cores, then 1,500
    # decoder-only steps (`--refine`) while the later stages already use the codes. At 1,500 steps
    # the autoencoder kept only ~15% of a wave's sideways swing (waves reconstructed 0 of 12 val/test
    # singles, even without the codebook); 4,500 keep ~58% (10 of 12) and reconstructed
    # compositions pass the caption checks 85% of the time instead of 68%.
    "small": VQPreset(
        name="small",
        num_codes=512,
        code_dim=64,
        width=128,
        depth=3,
        down_layers=2,
        window=64,
        train=TrainConfig(
            batch_size=64,
            lr=1e-3,
            total_steps=4500,
            warmup_steps=100,
            schedule="cosine",
            min_lr_ratio=0.05,
            weight_decay=0.0,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=250,
            log_every=25,
        ),
        # Session VQ on real + procedural data, 1,000 refinement steps (docs/experiments.md): decoded
        # planted feet of held-out real takes slid 0.109 m/s without the term, 0.047 at 0.25, 0.042
        # at 0.5 and 0.031 at 2 (real 0.013), the root-relative error rising from 33.2 mm to 34.5,
        # 35.5 and 38.6: 0.25 buys most of the fix for 1 mm.
        refine_foot_velocity_weight=0.25,
    ),
    # The small model on a shorter schedule: with "session" presets in every stage the whole pipeline
    # (real data converted, every evaluation) fits one working session on 2 CPU cores.
    "session": VQPreset(
        name="session",
        num_codes=512,
        code_dim=64,
        width=128,
        depth=3,
        down_layers=2,
        window=64,
        train=TrainConfig(
            batch_size=64,
            lr=1e-3,
            total_steps=3500,
            warmup_steps=100,
            schedule="cosine",
            min_lr_ratio=0.05,
            weight_decay=0.0,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=250,
            log_every=25,
        ),
        refine_steps=1000,
        refine_foot_velocity_weight=0.25,  # as small's
    ),
    # The paper's sizes (512 x 512 codebook, width 512, depth 3, x4) and the official code's lr,
    # batch and windows; warm-up then step decay as T2M-GPT.
    "paper": VQPreset(
        name="paper",
        num_codes=512,
        code_dim=512,
        width=512,
        depth=3,
        down_layers=2,
        window=196,
        train=TrainConfig(
            batch_size=256,
            lr=5e-4,
            total_steps=300_000,
            warmup_steps=1000,
            schedule="step",
            milestones=(200_000,),
            gamma=0.05,
            weight_decay=0.0,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=5000,
            log_every=100,
        ),
    ),
}


@dataclass(frozen=True)
class VQRunRequest:
    data_dir: Path
    out_dir: Path
    preset: str = "small"
    resume: bool = False
    max_steps: int | None = None
    max_minutes: float | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)  # preset fields replaced (tests, tuning)
    refine: Path | None = None  # a finished VQ run whose decoder alone trains further


def resolve_preset(name: str, overrides: dict[str, Any] | None = None) -> VQPreset:
    """The named preset with `overrides` applied (keys of VQPreset, or train.<key> for TrainConfig)."""
    return override_preset(choose_preset(PRESETS, name), overrides)


def vq_step(
    model: nn.Module, batch: dict, device: torch.device, step: int
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    output = model(batch["motion"], batch["mask"])
    return output.loss, {
        "recon": output.recon_loss.detach(),
        "position": output.position_loss.detach(),
        "commit": output.commit_loss.detach(),
        "perplexity": output.perplexity.detach(),
        "codes_reset": output.num_reset,
    }


class RefinementOutput(NamedTuple):
    output: VQVAEOutput
    foot_velocity_loss: torch.Tensor  # m/s (training.foot_velocity)


class DecoderRefinement(VQVAE):
    """A VQ-VAE whose encoder and codebook are fixed: only the decoder learns, on the feature losses
    plus, with `foot_velocity_weight`, the feet's world-space velocity error (unnormalised through
    `normalizer`).

    Its state dict is a plain VQVAE's (the normalisation buffers are not saved), so the refined run
    loads like any other."""

    def __init__(
        self,
        config: VQVAEConfig,
        normalizer: Normalizer,
        skeleton: Skeleton,
        foot_velocity_weight: float = 0.0,
    ):
        super().__init__(config)
        for parameter in self.encoder.parameters():
            parameter.requires_grad_(False)
        self.skeleton = skeleton
        self.foot_velocity_weight = float(foot_velocity_weight)
        self.register_buffer("feature_mean", torch.tensor(normalizer.mean, dtype=torch.float32), persistent=False)
        self.register_buffer("feature_std", torch.tensor(normalizer.std, dtype=torch.float32), persistent=False)

    def forward(self, motion: torch.Tensor, mask: torch.Tensor | None = None) -> RefinementOutput:
        frame_mask = self._check_motion(motion, mask)
        token_mask = self._token_mask(frame_mask)
        with torch.no_grad():
            latents = self.encoder((motion * frame_mask[..., None]).permute(0, 2, 1), frame_mask)
            indices, quantized = self._quantize(latents, token_mask)
        reconstruction = self.decoder(quantized, frame_mask).permute(0, 2, 1)
        recon_loss = masked_smooth_l1(reconstruction, motion, frame_mask)
        pos = self.config.position_slice
        position_loss = masked_smooth_l1(reconstruction[..., pos], motion[..., pos], frame_mask)
        foot_loss = foot_velocity_loss(
            reconstruction * self.feature_std + self.feature_mean,
            motion * self.feature_std + self.feature_mean,
            frame_mask,
            self.skeleton,
        )
        loss = recon_loss + self.config.position_weight * position_loss + self.foot_velocity_weight * foot_loss
        counts = torch.bincount(indices[token_mask], minlength=self.config.num_codes).float()
        zero = torch.zeros((), device=motion.device)
        output = VQVAEOutput(
            reconstruction,
            loss,
            recon_loss,
            position_loss,
            zero,
            perplexity_from_counts(counts),
            indices,
            torch.zeros((), dtype=torch.long),
        )
        return RefinementOutput(output, foot_loss)


def refine_step(
    model: nn.Module, batch: dict, device: torch.device, step: int
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    refined = model(batch["motion"], batch["mask"])
    output = refined.output
    return output.loss, {
        "recon": output.recon_loss.detach(),
        "position": output.position_loss.detach(),
        "foot_velocity": refined.foot_velocity_loss.detach(),
        "perplexity": output.perplexity.detach(),
    }


def _run_config(request: VQRunRequest, preset: VQPreset, reader: HumanML3DReader, model_config: VQVAEConfig) -> dict:
    skeleton = reader.skeleton
    return {
        "stage": STAGE,
        "preset": preset.name,
        "seed": request.seed,
        "data": {
            "dir": str(Path(request.data_dir).resolve()),
            "skeleton": skeleton.name,
            "feature_dim": reader.feature_dim,
            "num_joints": skeleton.num_joints,
            "fps": skeleton.fps,
            "split": "train",
        },
        "builds_on": {},
        # the effective statistics the model sees: Std already divided by feature_bias where it applies
        "normalization": {"mean": MEAN_FILE, "std": STD_FILE, "feature_bias": FEATURE_BIAS},
        "window": preset.window,
        "model": model_config.to_dict(),
        "train": preset.train.to_dict(),
    }


def training_normalizer(reader: HumanML3DReader) -> Normalizer:
    """The data folder's Mean/Std with the root and foot-contact dims up-weighted (T2M's feat_bias)."""
    mean, std = reader.mean_std()
    return Normalizer.from_statistics(mean, std, reader.skeleton, feature_bias=FEATURE_BIAS)


def _prepare_run(
    run: RunDirectory, request: VQRunRequest, config: dict, normalizer: Normalizer, context: DistContext
) -> None:
    """Write the run's config and normalisation, or check them against an existing run on resume."""

    def same_skeleton(previous: dict) -> None:
        if previous["data"]["skeleton"] != config["data"]["skeleton"]:
            raise ValueError(f"{run.config_path}: the run was trained on the {previous['data']['skeleton']} skeleton")

    prepare_run(
        run,
        config,
        resume=request.resume,
        context=context,
        must_match=("stage", "preset", "seed", "data", "model", "train", "window", "refines"),
        normalizer=normalizer,
        check=same_skeleton,
    )


def train_vq(request: VQRunRequest) -> TrainResult:
    context = init_distributed(request.device)
    try:
        device = resolve_device(request.device, context.local_rank)
        use_deterministic_algorithms(device)
        preset = resolve_preset(request.preset, request.overrides)
        reader = HumanML3DReader(request.data_dir, cache=True)
        model_config = preset.model_config(reader.feature_dim, reader.skeleton.num_joints)
        normalizer = training_normalizer(reader)
        dataset = MotionWindowDataset(
            reader,
            "train",
            window=preset.window,
            seed=request.seed,
            normalizer=normalizer,
            min_frames=MIN_CLIP_FRAMES,
        )
        seed_everything(request.seed + context.rank)
        run = RunDirectory(request.out_dir)
        if request.refine is not None:
            return _refine_decoder(request, preset, reader, context, device, run)
        model = VQVAE(model_config)
        trainer = Trainer(
            run=run,
            model=model,
            train=preset.train,
            dataset=dataset,
            collate_fn=collate_motion,
            step_fn=vq_step,
            device=device,
            seed=request.seed,
            context=context,
            max_steps=request.max_steps,
            max_minutes=request.max_minutes,
            progress=request.progress,
        )
        _prepare_run(run, request, _run_config(request, preset, reader, model_config), normalizer, context)
        return trainer.fit(resume=request.resume)
    finally:
        shutdown_distributed()


def _refine_decoder(
    request: VQRunRequest,
    preset: VQPreset,
    reader: HumanML3DReader,
    context: DistContext,
    device: torch.device,
    run: RunDirectory,
) -> TrainResult:
    source = load_vq_run(request.refine)
    if source.config["data"]["skeleton"] != reader.skeleton.name:
        raise ValueError(
            f"{request.refine} was trained on the {source.config['data']['skeleton']} skeleton, "
            f"{request.data_dir} holds {reader.skeleton.name} data"
        )
    model_config = source.model.config
    source_state = source.model.state_dict()
    frozen_sha = frozen_part_sha256(source_state)
    dataset = MotionWindowDataset(
        reader,
        "train",
        window=int(source.config.get("window", preset.window)),
        seed=request.seed,
        normalizer=source.normalizer,
        min_frames=MIN_CLIP_FRAMES,
    )
    preset = replace(
        preset,
        train=replace(
            preset.train,
            total_steps=preset.refine_steps,
            warmup_steps=min(preset.train.warmup_steps, preset.refine_steps // 10),
        ),
    )
    seed_everything(request.seed + context.rank)
    model = DecoderRefinement(
        model_config, source.normalizer, reader.skeleton, foot_velocity_weight=preset.refine_foot_velocity_weight
    )
    model.load_state_dict(source_state)
    trainer = Trainer(
        run=run,
        model=model,
        train=preset.train,
        dataset=dataset,
        collate_fn=collate_motion,
        step_fn=refine_step,
        device=device,
        seed=request.seed,
        context=context,
        max_steps=request.max_steps,
        max_minutes=request.max_minutes,
        progress=request.progress,
    )
    config = _run_config(request, preset, reader, model_config)
    config["window"] = dataset.window
    # Only hashes are matched on resume; where the source lives may change (a copied work folder).
    config["builds_on"] = {"vq": str(Path(request.refine).resolve())}
    config["refines"] = {"weights_sha256": sha256_file(source.weights), "frozen_sha256": frozen_sha}
    if preset.refine_foot_velocity_weight:  # absent when off, as in runs made before the term existed
        config["refines"]["foot_velocity_weight"] = preset.refine_foot_velocity_weight
    _prepare_run(run, request, config, source.normalizer, context)
    result = trainer.fit(resume=request.resume)
    if frozen_part_sha256(model.state_dict()) != frozen_sha:
        raise RuntimeError("decoder refinement changed the encoder or the codebook")
    return result


# -- loading a trained run ------------------------------------------------------------------------
@dataclass
class TrainedVQ:
    model: VQVAE
    config: dict  # the run's config.json
    normalizer: Normalizer  # the normalisation the model was trained with
    weights: Path


def load_vq(path: str | os.PathLike, device: torch.device | str = "cpu") -> TrainedVQ:
    """A VQ run (`load_vq_run`) or a bundle's VQ stage (`load_vq_bundle`)."""
    return load_vq_bundle(path, device) if is_bundle(path) else load_vq_run(path, device)


def load_vq_bundle(bundle_dir: str | os.PathLike, device: torch.device | str = "cpu") -> TrainedVQ:
    """A bundle's VQ-VAE with the bundle's normalisation, for evaluating a bundle without its runs."""
    from backend.bundle import load_bundle, load_vq_model

    bundle = load_bundle(bundle_dir)
    return TrainedVQ(
        model=load_vq_model(bundle, device),
        config=bundle.stage_run_config(STAGE),
        normalizer=bundle.normalizer(),
        weights=Path(bundle.stages["vq"].weights),
    )


def load_vq_run(run_dir: str | os.PathLike, device: torch.device | str = "cpu") -> TrainedVQ:
    """The model of a VQ run (final weights, else the newest readable checkpoint), in eval mode."""
    run, config = open_run(run_dir, STAGE)
    model = VQVAE(VQVAEConfig.from_dict(config["model"]))
    state, weights = trained_state(run)
    model.load_state_dict(state)
    model.to(device).eval()
    return TrainedVQ(model=model, config=config, normalizer=run_normalizer(run, config), weights=Path(weights))
