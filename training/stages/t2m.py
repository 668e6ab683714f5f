"""Stage 3: LaMP-T2M, a masked token transformer over the frozen VQ-VAE's codes, conditioned on the
frozen LaMP model's text condition; then a length estimator on LaMP text features.

    train_t2m(T2MRunRequest(data_dir, vq_dir, lamp_dir, out_dir, preset="small", ...)) -> T2MTrainResult
    load_t2m_run(run_dir, device) -> TrainedT2M
    generate_motion(trained, texts, frames=None, seeds=None, ...) -> GeneratedMotion
    inpaint_motion(trained, texts, motion, keep_frames, seeds=None, ...) -> GeneratedMotion

Both frozen models are loaded from their runs (the LaMP run's loader checks that its VQ weights are
the ones it was trained with). Codes come from the VQ encoder on each random crop, each crop encoded
once (`CropCodes`); LaMP's text conditions depend only on the caption, so they are computed once per
caption and cached (`ConditionCache`). The run's config.json records the VQ and LaMP runs and the
SHA-256 of the weights used. After the transformer, a small classifier over token counts is trained
on the LaMP text embeddings of the training captions and their counts (backend.models.length_estimator;
length_estimator.safetensors + length_estimator.json, with its test error next to that of
predicting the training mean).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from backend.generation import ConditionCache, GeneratedMotion, GenerationModels, generate_features, inpaint_features
from backend.models.length_estimator import LengthEstimator, LengthEstimatorConfig
from backend.models.t2m import MaskedTokenTransformer, T2MConfig, masked_token_loss
from training.data import HumanML3DReader, collate_text_motion
from training.data.compose import ComposedTextMotionDataset, composition_rules
from training.guidance_choice import read_guidance_choice
from training.infra import (
    CheckpointError,
    DistContext,
    RunDirectory,
    TrainConfig,
    Trainer,
    choose_preset,
    init_distributed,
    override_preset,
    resolve_device,
    seed_everything,
    shutdown_distributed,
    unwrap_model,
    use_deterministic_algorithms,
)
from training.infra.files import atomic_write_json, sha256_file
from training.stages.common import (
    WarmStart,
    check_same_shape,
    check_same_weights,
    check_skeleton,
    is_bundle,
    open_run,
    prepare_run,
    trained_state,
)
from training.stages.lamp import TrainedLamp, load_lamp_run

STAGE = "t2m"
LENGTH_WEIGHTS = "length_estimator.safetensors"
LENGTH_RECORD = "length_estimator.json"
GUIDANCE_BY_SKELETON = {"t2m": 4.0, "kit": 2.0}  # the paper's CFG scales (eq. 4's a)


@dataclass(frozen=True)
class LengthTraining:
    steps: int = 1500
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 256
    count_slots: int = 2  # counts read as numbers (backend.models.length_estimator)


@dataclass(frozen=True)
class T2MPreset:
    """Transformer sizes and training settings; the VQ and LaMP runs supply codes and condition sizes."""

    name: str
    model: T2MConfig
    train: TrainConfig
    length: LengthTraining = LengthTraining()
    max_frames: int = 196
    compositions: int = 0  # synthetic two-clip compositions added to train (training.data.compose)
    # Copies of train clips played faster or slower (training.data.tempo), so a count cannot be read
    # off the length. Off: with 1,600 of them held-out singles fell 52% -> 38% and compositions
    # 49% -> 45% of the caption checks (3 seeds; docs/experiments.md, "Retimed copies").
    retimed: int = 0
    max_tempo_change: float = 0.25  # a copy plays at 1 / 1.25 to 1.25 times the clip's speed


PRESETS: dict[str, T2MPreset] = {
    # CPU-sized for the embedded corpus. Beyond the paper, the caption's LaMP token states follow the
    # pooled query condition in the prefix (T2MConfig.text_tokens, all 32 of LaMP's): against the
    # pooled condition alone, FID 0.080 -> 0.059, top-3 0.944 -> 0.980 and held-out compositions
    # 12% -> 22% of the caption checks (the issue 5 note). bf16 autocast (native on this CPU, fp32
    # elsewhere) makes the longer prefix cheaper than fp32 without it (3,000 steps took ~22 minutes).
    # Each code position also embeds its distance to the clip's end (T2MConfig.positions_from_end),
    # so the causal model knows the duration it paces a count to: at a = 0, held-out singles 42% ->
    # 52% and compositions 22% -> 29% of the caption checks (2 seeds), val FID 0.062 -> 0.051.
    # 1,600 synthetic two-clip compositions join train (training.data.compose, never in a held-out
    # order): on the earlier bundle's VQ and LaMP, held-out compositions pass 39% -> 52% of the
    # caption checks (2 seeds, n = 304), test top-3 0.984 and FID 0.039 unchanged.
    # 5,000 steps at lr 1e-3: against 3,000 at 5e-4 held-out singles 51.9% -> 69.2% and compositions
    # 48.9% -> 63.8% of the caption checks (3 seeds x 204 prompts, the bundle's run); the 3,000-step
    # run's claps were damped (wrists closing to 0.3-0.6 shoulder widths, real 0.2), so neighbouring
    # claps merged even on training prompts. 7,000 steps at 5e-4 (the previous bundle's) gave 65.4% /
    # 67.8% in 78 minutes; this schedule trades 4 points of compositions for 4 of singles, in 44.
    # lr 2e-3 fits train better (final loss 1.54 against 1.64) but passes 60.3% / 62.1% held out.
    "small": T2MPreset(
        name="small",
        model=T2MConfig(
            width=128, layers=4, heads=4, ff_multiplier=4, dropout=0.1, text_tokens=32, positions_from_end=True
        ),
        train=TrainConfig(
            batch_size=64,
            lr=1e-3,
            total_steps=5000,
            warmup_steps=200,
            schedule="cosine",
            min_lr_ratio=0.05,
            weight_decay=0.01,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=500,
            log_every=25,
            precision="bf16",
        ),
        compositions=1600,
    ),
    # The small model on a shorter schedule (the vq preset "session" says why).
    "session": T2MPreset(
        name="session",
        model=T2MConfig(
            width=128, layers=4, heads=4, ff_multiplier=4, dropout=0.1, text_tokens=32, positions_from_end=True
        ),
        train=TrainConfig(
            batch_size=64,
            lr=1e-3,
            total_steps=2000,
            warmup_steps=100,
            schedule="cosine",
            min_lr_ratio=0.05,
            weight_decay=0.01,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=250,
            log_every=25,
            precision="bf16",
        ),
        length=LengthTraining(steps=1000),
        compositions=1600,
    ),
    # The paper's: 6 layers, 6 heads, width 384; warm-up to 2e-4 over 2000 iterations; batch 64 (MoMask).
    "paper": T2MPreset(
        name="paper",
        model=T2MConfig(width=384, layers=6, heads=6, ff_multiplier=4, dropout=0.1),
        train=TrainConfig(
            batch_size=64,
            lr=2e-4,
            total_steps=150_000,
            warmup_steps=2000,
            schedule="cosine",
            min_lr_ratio=0.0,
            weight_decay=1e-5,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=5000,
            log_every=100,
        ),
    ),
}


@dataclass(frozen=True)
class T2MRunRequest:
    data_dir: Path
    vq_dir: Path
    lamp_dir: Path
    out_dir: Path
    preset: str = "small"
    resume: bool = False
    max_steps: int | None = None
    max_minutes: float | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)  # "train.x", "model.x", "length.x", "max_frames"
    init_from: Path | None = None  # a bundle or T2M run whose transformer this run starts from (warm_start)


@dataclass
class T2MTrainResult:
    step: int
    stop_reason: str
    checkpoint: str
    length_estimator: dict | None  # length_estimator.json


def resolve_preset(name: str, overrides: dict[str, Any] | None = None) -> T2MPreset:
    """The named preset with `overrides` (train.<key>, model.<key>, length.<key>, or a T2MPreset field)."""
    return override_preset(choose_preset(PRESETS, name), overrides, sections=("train", "model", "length"))


# -- the frozen condition -------------------------------------------------------------------------
# ConditionCache (captions -> cached prepared conditions) lives in backend.generation, shared with serving.


class CropCodes:
    """The frozen VQ encoder's codes of training crops, each crop encoded once.

    A crop is named by its item id, first frame within the clip and length (the batch's `ids`,
    `offsets`, `lengths`), and its codes never change: the encoder is frozen and masks the padding
    at every level, so they do not depend on the rest of the batch. The embedded corpus has about
    23,000 crops, so after the first epochs a step no longer runs the encoder (70-110 ms of a
    450-660 ms small-preset step on 2 cores); HumanML3D's clips (up to 199 frames, about 12 crops
    each) make about 300,000, some 40 MB as int16 arrays. A batch without `offsets` is encoded whole,
    every time."""

    def __init__(self, encoder):
        self.encoder = encoder
        self._codes: dict[tuple[str, int, int], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._codes)

    def __call__(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(codes (B, N) long, -1 past each length; token lengths (B,)) of the batch's crops."""
        motion, lengths = batch["motion"], batch["lengths"]
        if "offsets" not in batch:
            tokens = self.encoder(motion, lengths)
            return tokens.codes, tokens.lengths
        keys = list(zip(batch["ids"], batch["offsets"], lengths.tolist()))
        missing = list({key: row for row, key in enumerate(keys) if key not in self._codes}.values())
        if missing:
            rows = torch.tensor(missing)
            tokens = self.encoder(motion[rows], lengths[rows])
            for row, codes, count in zip(missing, tokens.codes.cpu().numpy(), tokens.lengths.tolist()):
                self._codes[keys[row]] = codes[:count].astype(np.int16 if codes.max(initial=0) < 2**15 else np.int32)
        num_tokens = -(-motion.shape[1] // self.encoder.downsample)  # as the encoder pads
        out = np.full((len(keys), num_tokens), -1, dtype=np.int64)
        for row, key in enumerate(keys):
            codes = self._codes[key]
            out[row, : codes.shape[0]] = codes
        codes = torch.from_numpy(out)
        return codes.to(motion.device), (codes >= 0).sum(dim=1).to(motion.device)


def make_step_fn(encoder, conditions: ConditionCache):
    """The trainer's step: VQ codes of the crops (`CropCodes`), cached conditions, the masked-token loss."""
    crop_codes = CropCodes(encoder)

    def step(model, batch: dict, device: torch.device, step: int):
        codes, lengths = crop_codes(batch)
        condition = conditions(batch["texts"], device)
        config = unwrap_model(model).config
        result = masked_token_loss(model, config, codes, lengths, condition)
        return result.loss, {"accuracy": result.accuracy, "masked_tokens": result.masked_tokens.float()}

    return step


# -- the run ---------------------------------------------------------------------------------------
def _model_config(preset: T2MPreset, lamp: TrainedLamp, skeleton: str) -> T2MConfig:
    vq_config = lamp.encoder.vqvae.config
    changes = dict(
        num_codes=vq_config.num_codes,
        max_tokens=preset.max_frames // vq_config.downsample,
        condition_dim=lamp.model.bert_config.hidden_size,
        num_queries=lamp.model.config.num_queries,
    )
    changes["guidance"] = GUIDANCE_BY_SKELETON.get(skeleton, preset.model.guidance)  # "model.guidance" overrides
    return replace(preset.model, **changes)


# The fields that fix a transformer's parameter shapes and what its inputs mean: a warm start needs
# them equal; dropout, masking and the sampling settings may differ.
ARCHITECTURE_FIELDS = (
    "num_codes",
    "max_tokens",
    "condition_dim",
    "num_queries",
    "condition_mode",
    "condition_source",
    "text_tokens",
    "count_tokens",
    "positions_from_end",
    "width",
    "layers",
    "heads",
    "ff_multiplier",
)


def _same_codes(trained_vqvae: torch.nn.Module, vqvae: torch.nn.Module) -> bool:
    """Whether two VQ-VAEs turn motion into the same codes: equal encoders and codebooks (a refined
    decoder may differ)."""
    mine, theirs = vqvae.state_dict(), trained_vqvae.state_dict()
    names = [name for name in mine if name.startswith(("encoder.", "quantizer."))]
    return all(
        name in theirs
        and theirs[name].shape == mine[name].shape
        and torch.equal(theirs[name].float(), mine[name].float())
        for name in names
    )


def warm_start(source: Path, model_config: T2MConfig, vqvae: torch.nn.Module) -> WarmStart:
    """The transformer of a trained T2M (a bundle's, or a T2M run's) for a run that starts from it:
    new data (real motion, say) added to what a procedural bundle's T2M learned, so that what the
    first data taught (the prompts users rely on, counts) is a starting point rather than relearned.
    Refuses a transformer of another shape, or one that predicts another VQ-VAE's codes."""
    from backend.bundle import BundleError

    try:
        trained = load_t2m(source)
    except (BundleError, CheckpointError, OSError, ValueError, KeyError) as error:
        raise ValueError(f"--init-from {source}: {error}") from None
    check_same_shape(source, "T2M", trained.model.config, model_config, ARCHITECTURE_FIELDS)
    if not _same_codes(trained.vqvae, vqvae):
        raise ValueError(
            f"--init-from {source}: its T2M predicts another VQ-VAE's codes (the encoders or codebooks "
            "differ from this run's VQ-VAE)"
        )
    return WarmStart(Path(source).resolve(), sha256_file(trained.weights), trained.model.state_dict())


def _run_config(
    request: T2MRunRequest,
    preset: T2MPreset,
    reader,
    lamp: TrainedLamp,
    model_config: T2MConfig,
    start: WarmStart | None = None,
) -> dict:
    vq_weights = Path(lamp.config["builds_on"]["vq_weights"])
    return {
        "stage": STAGE,
        "preset": preset.name,
        "seed": request.seed,
        "data": {
            "dir": str(Path(request.data_dir).resolve()),
            "skeleton": reader.skeleton.name,
            "feature_dim": reader.feature_dim,
            "fps": reader.skeleton.fps,
            "split": "train",
        },
        "builds_on": {
            "vq": str(Path(request.vq_dir).resolve()),
            "vq_weights_sha256": sha256_file(vq_weights) if vq_weights.is_file() else None,
            "lamp": str(Path(request.lamp_dir).resolve()),
            "lamp_weights": str(lamp.weights),
            "lamp_weights_sha256": sha256_file(lamp.weights),
        },
        "max_frames": preset.max_frames,
        "model": model_config.to_dict(),
        "train": preset.train.to_dict(),
        "length": vars(preset.length).copy(),
        # recorded only when on, so runs from before the option resume unchanged
        **({"compositions": preset.compositions} if preset.compositions else {}),
        **({"retimed": preset.retimed, "max_tempo_change": preset.max_tempo_change} if preset.retimed else {}),
        **({} if start is None else {"init_from": start.record()}),
    }


def _prepare_run(run: RunDirectory, request: T2MRunRequest, config: dict, context: DistContext) -> None:
    prepare_run(
        run,
        config,
        resume=request.resume,
        context=context,
        must_match=(
            "stage",
            "preset",
            "seed",
            "data",
            "model",
            "train",
            "max_frames",
            "compositions",
            "retimed",
            "max_tempo_change",
            "init_from",
        ),
        model_config=T2MConfig,
        check=lambda previous: check_same_weights(run, previous, config, "lamp_weights_sha256", "LaMP"),
    )


def train_t2m(request: T2MRunRequest) -> T2MTrainResult:
    context = init_distributed(request.device)
    try:
        device = resolve_device(request.device, context.local_rank)
        use_deterministic_algorithms(device)
        preset = resolve_preset(request.preset, request.overrides)
        lamp = load_lamp_run(request.lamp_dir, device, vq_dir=str(request.vq_dir))
        reader = HumanML3DReader(request.data_dir, cache=True)
        check_skeleton(request.data_dir, reader.skeleton.name, "LaMP", request.lamp_dir, lamp.config)
        for param in lamp.model.parameters():
            param.requires_grad_(False)
        model_config = _model_config(preset, lamp, reader.skeleton.name)
        if "model.guidance" in request.overrides:
            model_config = replace(model_config, guidance=float(request.overrides["model.guidance"]))
        families, forbidden = (
            composition_rules(request.data_dir) if preset.compositions or preset.retimed else (None, ())
        )
        train_set = ComposedTextMotionDataset(
            reader,
            "train",
            compositions=preset.compositions,
            seed=request.seed,
            families=families,
            forbidden=forbidden,
            retimed=preset.retimed,
            max_tempo_change=preset.max_tempo_change,
            normalizer=lamp.normalizer,
            max_length=preset.max_frames,
        )
        seed_everything(request.seed + context.rank)
        model = MaskedTokenTransformer(model_config)
        start = None
        if request.init_from is not None:
            start = warm_start(Path(request.init_from), model_config, lamp.encoder.vqvae)
            model.load_state_dict(start.state)  # a resumed run then loads its checkpoint over it
        conditions = ConditionCache(lamp.model, model_config)
        run = RunDirectory(request.out_dir)
        _prepare_run(run, request, _run_config(request, preset, reader, lamp, model_config, start), context)
        trainer = Trainer(
            run=run,
            model=model,
            train=preset.train,
            dataset=train_set,
            collate_fn=collate_text_motion,
            step_fn=make_step_fn(lamp.encoder, conditions),
            device=device,
            seed=request.seed,
            context=context,
            max_steps=request.max_steps,
            max_minutes=request.max_minutes,
            progress=request.progress,
        )
        result = trainer.fit(resume=request.resume)
        record = None
        # The estimator is independent of the transformer and cheap: (re)fit it at every clean stop.
        if context.is_main and result.stop_reason != "interrupted":
            record = train_length_estimator(run, lamp, reader, preset, request.seed)
        context.barrier()
        return T2MTrainResult(
            step=result.step, stop_reason=result.stop_reason, checkpoint=result.checkpoint, length_estimator=record
        )
    finally:
        shutdown_distributed()


# -- the length estimator -------------------------------------------------------------------------
def caption_lengths(reader: HumanML3DReader, split: str, max_frames: int) -> tuple[list[str], torch.Tensor]:
    """Every caption of a split's clips -> (captions, token counts (M,))."""
    texts, tokens = [], []
    for clip in reader.clips(split, captions=True):
        count = min(clip.length - clip.length % 4, max_frames) // 4
        for caption in clip.captions:
            texts.append(caption.text)
            tokens.append(count)
    if not texts:
        raise ValueError(f"{reader.root}: split {split!r} has no captions")
    return texts, torch.tensor(tokens, dtype=torch.long)


@torch.no_grad()
def length_inputs(estimator: LengthEstimator, lamp, texts: list[str], batch_size: int = 128) -> torch.Tensor:
    return torch.cat(
        [estimator.inputs(lamp.encode_text, texts[i : i + batch_size]).cpu() for i in range(0, len(texts), batch_size)]
    )


def train_length_estimator(
    run: RunDirectory, lamp: TrainedLamp, reader: HumanML3DReader, preset: T2MPreset, seed: int
) -> dict:
    """Fit the token-count classifier (on the CPU: it is tiny) on the training captions' LaMP text
    embeddings (and counts); score it on the test (else val) split against predicting the training mean."""
    settings = preset.length
    texts, tokens = caption_lengths(reader, "train", preset.max_frames)
    max_tokens = preset.max_frames // lamp.encoder.downsample
    config = LengthEstimatorConfig(
        input_dim=lamp.model.config.embed_dim,
        hidden=settings.hidden,
        max_tokens=max_tokens,
        count_slots=settings.count_slots,
        min_tokens=min(int(tokens.min()), max(1, reader.skeleton.min_frames // 4)),
    )
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    estimator = LengthEstimator(config)
    features = length_inputs(estimator, lamp.model, texts)
    optimizer = torch.optim.AdamW(estimator.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    estimator.train()
    for step in range(settings.steps):
        batch = torch.randint(0, features.shape[0], (min(settings.batch_size, features.shape[0]),), generator=generator)
        loss = estimator.loss(features[batch], tokens[batch])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    estimator.eval()
    record: dict[str, Any] = {
        "config": config.to_dict(),
        "train_captions": int(features.shape[0]),
        "final_train_loss": float(loss.detach()),
    }
    splits = reader.available_splits()
    split = "test" if "test" in splits else "val" if "val" in splits else None
    if split is not None:
        test_texts, test_tokens = caption_lengths(reader, split, preset.max_frames)
        predicted = estimator.predict_tokens(length_inputs(estimator, lamp.model, test_texts))
        train_mean = float(tokens.float().mean())
        record.update(
            split=split,
            test_captions=int(test_tokens.shape[0]),
            mae_tokens=float((predicted - test_tokens).abs().float().mean()),
            mean_baseline_mae_tokens=float((test_tokens.float() - train_mean).abs().mean()),
        )
    tensors = {k: v.detach().contiguous().cpu() for k, v in estimator.state_dict().items()}
    tmp = run.path / f".{LENGTH_WEIGHTS}.tmp"
    save_file(tensors, str(tmp))
    os.replace(tmp, run.path / LENGTH_WEIGHTS)
    atomic_write_json(run.path / LENGTH_RECORD, record)
    return record


# -- loading a trained run and generating ---------------------------------------------------------
@dataclass
class TrainedT2M:
    model: MaskedTokenTransformer
    lamp: TrainedLamp  # model, frozen VQ encoder (lamp.encoder.vqvae decodes), normaliser
    length_estimator: LengthEstimator | None
    config: dict
    weights: Path
    conditions: ConditionCache = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.conditions = ConditionCache(self.lamp.model, self.model.config)

    @property
    def vqvae(self):
        return self.lamp.encoder.vqvae

    @property
    def generation_models(self) -> GenerationModels:
        return GenerationModels(
            t2m=self.model,
            lamp=self.lamp.model,
            vqvae=self.vqvae,
            length_estimator=self.length_estimator,
            conditions=self.conditions,
        )


def load_t2m(path: str | os.PathLike, device: torch.device | str = "cpu", vq_dir: str | None = None) -> TrainedT2M:
    """A T2M run (`load_t2m_run`, optionally decoding with another VQ run) or a bundle (`load_t2m_bundle`)."""
    if is_bundle(path, run_only=vq_dir, refusal="--vq applies to a T2M run; a bundle decodes with its own VQ"):
        return load_t2m_bundle(path, device)
    return load_t2m_run(path, device, vq_dir=vq_dir)


def load_t2m_bundle(bundle_dir: str | os.PathLike, device: torch.device | str = "cpu") -> TrainedT2M:
    """A bundle's T2M transformer, length estimator and LaMP, generating with the bundle's default
    guidance and iterations (as the engine does)."""
    from backend.bundle import load_bundle, load_length_estimator, load_t2m_model
    from training.stages.lamp import load_lamp_bundle

    bundle = load_bundle(bundle_dir)
    if "t2m" not in bundle.stages:
        raise ValueError(f"{bundle.path} has no t2m stage to evaluate")
    model = load_t2m_model(bundle, device)
    defaults = bundle.generation_defaults()
    model.config = replace(model.config, guidance=float(defaults["guidance"]), iterations=int(defaults["iterations"]))
    stage = bundle.stages["t2m"]
    return TrainedT2M(
        model=model,
        lamp=load_lamp_bundle(bundle_dir, device),
        length_estimator=load_length_estimator(bundle, device),
        config=bundle.stage_run_config(STAGE),
        weights=Path(stage.weights),
    )


def load_t2m_run(
    run_dir: str | os.PathLike,
    device: torch.device | str = "cpu",
    lamp_dir: str | None = None,
    vq_dir: str | None = None,
) -> TrainedT2M:
    """A T2M run's transformer (final weights, else the newest checkpoint), its LaMP and VQ runs (as
    recorded, or overridden) and its length estimator when trained. The transformer's default
    guidance is the one chosen on a validation split when the run has a current guidance.json
    (training.guidance_choice); otherwise the config's."""
    run, config = open_run(run_dir, STAGE)
    builds_on = config["builds_on"]
    lamp = load_lamp_run(lamp_dir or builds_on["lamp"], device, vq_dir=vq_dir or builds_on["vq"])
    if sha256_file(lamp.weights) != builds_on["lamp_weights_sha256"]:
        raise ValueError(f"{lamp.weights} is not the LaMP model this T2M run was trained with (SHA-256 differs)")
    model = MaskedTokenTransformer(T2MConfig.from_dict(config["model"]))
    state, weights = trained_state(run)
    model.load_state_dict(state)
    model.to(device).eval()
    try:
        choice = read_guidance_choice(run.path, weights)
    except ValueError as error:  # stale or malformed: the config's guidance stays the default
        warnings.warn(f"{error}; generating with the config's guidance {model.config.guidance}", stacklevel=2)
        choice = None
    if choice is not None:
        model.config = replace(model.config, guidance=choice.guidance)
    estimator = None
    if (run.path / LENGTH_RECORD).is_file() and (run.path / LENGTH_WEIGHTS).is_file():
        record = json.loads((run.path / LENGTH_RECORD).read_text())
        estimator = LengthEstimator(LengthEstimatorConfig.from_dict(record["config"]))
        estimator.load_state_dict(load_file(str(run.path / LENGTH_WEIGHTS)))
        estimator.to(device).eval()
    return TrainedT2M(model=model, lamp=lamp, length_estimator=estimator, config=config, weights=Path(weights))


@torch.no_grad()
def generate_motion(
    trained: TrainedT2M,
    texts: Sequence[str],
    frames: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    **options,
) -> GeneratedMotion:
    """Captions -> normalised motion features (`backend.generation.generate_features` on the run's
    models). `frames` per sample (multiples of 4 up to max_frames); None asks the length estimator.
    `seeds` per sample (default 0, 1, ...); options: guidance, iterations, attention, keep, keep_codes."""
    return generate_features(trained.generation_models, texts, frames, seeds, **options)


@torch.no_grad()
def inpaint_motion(
    trained: TrainedT2M,
    texts: Sequence[str],
    motion: torch.Tensor,
    keep_frames: Sequence[Sequence[tuple[int, int]]],
    seeds: Sequence[int] | None = None,
    **options,
) -> GeneratedMotion:
    """Temporal in-painting (`backend.generation.inpaint_features` on the run's models): motion
    (B, T, D) normalised features, keep_frames per sample a list of [start, end) frame ranges kept."""
    return inpaint_features(trained.generation_models, texts, motion, keep_frames, seeds, **options)
