"""Stage 2: LaMP language-motion pretraining on (caption, motion) pairs of the training split.

    train_lamp(LampRunRequest(data_dir, vq_dir, out_dir, preset="small", ...)) -> LampTrainResult

The motion side is the Stage 1 VQ-VAE of `vq_dir`, loaded from that run's weights and frozen (its
normalisation is the one this stage feeds it). Every `validate_every` steps the model is scored by
R@1 on the validation split (fixed crops, seed 0; hits by generator key when the corpus has keys)
and the best weights are kept as best.safetensors (with best.json). The run's config.json records
the VQ run it builds on and the SHA-256 of the VQ weights it used.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from backend.models.lamp import FrozenMotionEncoder, LampConfig, LampModel, resolve_bert_path
from backend.motion.normalize import Normalizer
from training.data import EvalTextMotionDataset, HumanML3DReader, TextMotionDataset, collate_text_motion
from training.eval.retrieval import embed_pairs, key_to_int, read_generator_keys, retrieval_figures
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
    MEAN_FILE,
    STD_FILE,
    WarmStart,
    check_same_shape,
    check_same_weights,
    check_skeleton,
    current_step,
    is_bundle,
    open_run,
    prepare_run,
    run_normalizer,
    trained_state,
)
from training.stages.vq import load_vq_run

STAGE = "lamp"
BEST_WEIGHTS = "best.safetensors"
BEST_RECORD = "best.json"
BEST_METADATA_KEY = "lamp_best"  # best.safetensors' metadata: the record of its step and validation


@dataclass(frozen=True)
class LampPreset:
    """Model and training settings; the VQ run supplies code_dim and num_codes."""

    name: str
    model: LampConfig
    train: TrainConfig
    validate_every: int  # steps between validations (best checkpoint by validation R@1)
    max_frames: int = 196  # crop length (196 frames = 49 VQ tokens = the 49 queries)
    needs_bert_path: bool = False  # the preset's BERT is not packaged: --bert must name it


PRESETS: dict[str, LampPreset] = {
    # CPU-sized: the packaged all-MiniLM-L6-v2 cut to its first 3 layers (cross-attention in 0 and 2),
    # mean-pooled text feature (MiniLM's [CLS] is nearly constant below its last layer), 49 queries,
    # batch 32, a schedule sized to about an hour on 2 busy CPU cores (measured 0.155 steps/s with
    # one thread while other jobs ran). lr 1e-3 collapses the embeddings; 1e-4 and 2e-4 learn.
    # Dropout 0.05, not BERT's 0.1: on the 4,500-step VQ, the same recipe with 0.1 learned a model
    # that works only with dropout on (in-batch accuracy 0.79 in training mode, 0.64 in eval mode;
    # val R@1 by key 0.38-0.56 against 0.70-0.84 on the earlier VQ). Without any dropout it
    # retrieves well (val 0.74 at step 110, 0.85 at 330) but its query outputs carry less for the
    # captioner (M2T on it: 53% of greedy captions name the right families, against 68%); 0.05
    # validates as well as no dropout (0.76 at 110, 0.86 at 440) and its captioner gets 72% right.
    # The pooled contrastive term keeps the one-vector motion embedding spread (LampConfig says why).
    "small": LampPreset(
        name="small",
        model=LampConfig(
            num_layers=3,
            num_queries=49,
            embed_dim=256,
            max_text_tokens=32,
            text_pooling="mean",
            dropout=0.05,
            pooled_contrastive_weight=1.0,
        ),
        train=TrainConfig(
            batch_size=32,
            lr=2e-4,
            total_steps=550,
            warmup_steps=50,
            schedule="cosine",
            min_lr_ratio=0.05,
            weight_decay=0.05,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=110,
            log_every=10,
        ),
        validate_every=110,
    ),
    # The small model on a shorter schedule (the vq preset "session" says why).
    "session": LampPreset(
        name="session",
        model=LampConfig(
            num_layers=3,
            num_queries=49,
            embed_dim=256,
            max_text_tokens=32,
            text_pooling="mean",
            dropout=0.05,
            pooled_contrastive_weight=1.0,
        ),
        train=TrainConfig(
            batch_size=32,
            lr=2e-4,
            total_steps=250,
            warmup_steps=25,
            schedule="cosine",
            min_lr_ratio=0.05,
            weight_decay=0.05,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=50,
            log_every=10,
        ),
        validate_every=50,
    ),
    # The paper's: BERT-base (not packaged: pass --bert), 49 queries of width 768, AdamW lr 1e-4,
    # betas (0.9, 0.99), weight decay 0.05, warm-up 2000 steps then cosine, batch 64.
    "paper": LampPreset(
        name="paper",
        model=LampConfig(num_layers=0, num_queries=49, embed_dim=256, max_text_tokens=32),
        train=TrainConfig(
            batch_size=64,
            lr=1e-4,
            total_steps=100_000,
            warmup_steps=2000,
            schedule="cosine",
            min_lr_ratio=0.0,
            weight_decay=0.05,
            betas=(0.9, 0.99),
            grad_clip=1.0,
            checkpoint_every=2000,
            log_every=50,
        ),
        validate_every=2000,
        needs_bert_path=True,
    ),
}


@dataclass(frozen=True)
class LampRunRequest:
    data_dir: Path
    vq_dir: Path
    out_dir: Path
    preset: str = "small"
    resume: bool = False
    max_steps: int | None = None
    max_minutes: float | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    bert_path: str | None = None  # None: the preset's (small: the packaged MiniLM)
    overrides: dict[str, Any] = field(default_factory=dict)  # preset fields: "validate_every", "train.x", "model.x"
    init_from: Path | None = None  # a bundle or LaMP run whose weights this run starts from (warm_start)


@dataclass
class LampTrainResult:
    step: int
    stop_reason: str
    checkpoint: str
    best: dict | None  # best.json: step and validation figures
    steps_per_s: float


def resolve_preset(name: str, overrides: dict[str, Any] | None = None, bert_path: str | None = None) -> LampPreset:
    """The named preset with `overrides` (keys of LampPreset, train.<key>, model.<key>) and the BERT."""
    preset = choose_preset(PRESETS, name)
    overrides = dict(overrides or {})
    if bert_path:
        overrides["model.bert_path"] = str(Path(bert_path).resolve())
    elif preset.needs_bert_path and not overrides.get("model.bert_path"):
        raise ValueError(
            f"preset {name!r} needs a BERT-base folder, which is not packaged: pass --bert PATH "
            "(a local Hugging Face folder with config.json, model.safetensors and the tokenizer)"
        )
    return override_preset(preset, overrides, sections=("train", "model"))


class PairCollator:
    """collate_text_motion + token ids of the captions + int64 generator keys (when the data has them)."""

    def __init__(self, tokenizer, max_text_tokens: int, keys: dict[str, str] | None):
        self.tokenizer = tokenizer
        self.max_text_tokens = max_text_tokens
        self.keys = keys

    def __call__(self, items: list[dict]) -> dict:
        batch = collate_text_motion(items)
        encoded = self.tokenizer(
            batch["texts"], padding="longest", truncation=True, max_length=self.max_text_tokens, return_tensors="pt"
        )
        batch["input_ids"] = encoded["input_ids"]
        batch["text_mask"] = encoded["attention_mask"].bool()
        if self.keys is not None:
            batch["keys"] = torch.tensor([key_to_int(self.keys.get(s, s)) for s in batch["source_ids"]])
        del batch["tokens"]
        return batch


def make_step_fn(encoder: FrozenMotionEncoder):
    """The trainer's step: frozen VQ features and codes of the crops, then the LaMP losses that the
    config schedules for this step."""

    def step(model, batch: dict, device: torch.device, step: int):
        tokens = encoder(batch["motion"], batch["lengths"])
        objectives = unwrap_model(model).config.objectives_at(step)
        out = model(
            batch["input_ids"],
            batch["text_mask"],
            tokens.features,
            tokens.lengths,
            tokens.codes,
            keys=batch.get("keys"),
            objectives=objectives,
        )
        metrics = {f"loss_{name}": value.detach() for name, value in out.parts.items()}
        metrics.update(out.metrics)
        return out.total, metrics

    return step


def validation_score(figures: dict, by_key: bool) -> float:
    """Mean of full-set t2m and m2t R@1 (by generator key when the data has keys)."""
    block = figures["by_key"] if by_key else figures
    return (block["full"]["t2m"]["R@1"] + block["full"]["m2t"]["R@1"]) / 2


def validate(model: LampModel, encoder, dataset, device, keys) -> dict:
    pairs = embed_pairs(model, encoder, dataset, device, keys=keys)
    figures = retrieval_figures(pairs, "max")
    if keys is not None:
        figures["by_key"] = retrieval_figures(pairs, "max", by_key=True)
    figures["score"] = validation_score(figures, keys is not None)
    return figures


# The fields that fix a LaMP's parameter shapes: a warm start needs them equal, the rest (losses,
# dropout, temperature) may differ between the bundle's run and this one.
ARCHITECTURE_FIELDS = (
    "num_layers",
    "num_queries",
    "embed_dim",
    "code_dim",
    "num_codes",
    "max_text_tokens",
    "cross_attention_every",
)


def warm_start(source: Path, model_config: LampConfig) -> WarmStart:
    """The weights of a trained LaMP (a bundle's, or a LaMP run's best) for a run that starts from
    them: continued pretraining on new data, where the text side keeps what the first data taught it
    (counts, say) while the motion side learns the new VQ-VAE's features. Refuses a LaMP of another
    shape or BERT."""
    from backend.bundle import BundleError

    try:
        trained = load_lamp(source)
    except (BundleError, CheckpointError, OSError, ValueError) as error:
        raise ValueError(f"--init-from {source}: {error}") from None
    check_same_shape(source, "LaMP", trained.model.config, model_config, ARCHITECTURE_FIELDS)
    if resolve_bert_path(trained.model.config.bert_path) != resolve_bert_path(model_config.bert_path):
        raise ValueError(f"--init-from {source}: its LaMP starts from another BERT than this run's")
    return WarmStart(Path(source).resolve(), sha256_file(trained.weights), trained.model.state_dict())


def _run_config(
    request, preset: LampPreset, reader, vq_run, vq_weights: Path, model_config: LampConfig, start: WarmStart | None
) -> dict:
    return {
        "stage": STAGE,
        "preset": preset.name,
        "seed": request.seed,
        "data": {
            "dir": str(Path(request.data_dir).resolve()),
            "skeleton": reader.skeleton.name,
            "feature_dim": reader.feature_dim,
            "split": "train",
        },
        "builds_on": {
            "vq": str(Path(request.vq_dir).resolve()),
            "vq_weights": str(vq_weights),
            "vq_weights_sha256": sha256_file(vq_weights),
        },
        "bert": {"path": str(resolve_bert_path(model_config.bert_path)), "packaged": not model_config.bert_path},
        "normalization": {"mean": MEAN_FILE, "std": STD_FILE, "from": "vq run"},
        "max_frames": preset.max_frames,
        "validate_every": preset.validate_every,
        "model": model_config.to_dict(),
        "train": preset.train.to_dict(),
        **({} if start is None else {"init_from": start.record()}),
    }


def _prepare_run(
    run: RunDirectory, request: LampRunRequest, config: dict, normalizer: Normalizer, context: DistContext
) -> None:
    prepare_run(
        run,
        config,
        resume=request.resume,
        context=context,
        must_match=("stage", "preset", "seed", "data", "model", "train", "max_frames", "init_from"),
        normalizer=normalizer,
        check=lambda previous: check_same_weights(run, previous, config, "vq_weights_sha256", "VQ"),
    )


def train_lamp(request: LampRunRequest) -> LampTrainResult:
    context = init_distributed(request.device)
    try:
        device = resolve_device(request.device, context.local_rank)
        use_deterministic_algorithms(device)
        preset = resolve_preset(request.preset, request.overrides, request.bert_path)
        vq = load_vq_run(request.vq_dir, device)
        reader = HumanML3DReader(request.data_dir, cache=True)
        check_skeleton(request.data_dir, reader.skeleton.name, "VQ", request.vq_dir, vq.config)
        vq_config = vq.model.config
        model_config = replace(preset.model, code_dim=vq_config.code_dim, num_codes=vq_config.num_codes)
        max_tokens = preset.max_frames // vq_config.downsample
        if max_tokens > model_config.num_queries:
            raise ValueError(
                f"crops of {preset.max_frames} frames give {max_tokens} VQ tokens but there are only "
                f"{model_config.num_queries} queries to predict them"
            )
        keys = read_generator_keys(request.data_dir)
        train_set = TextMotionDataset(
            reader, "train", seed=request.seed, normalizer=vq.normalizer, max_length=preset.max_frames
        )
        val_set = None
        if "val" in reader.available_splits():
            val_set = EvalTextMotionDataset(
                reader, "val", seed=0, normalizer=vq.normalizer, max_length=preset.max_frames
            )

        seed_everything(request.seed + context.rank)
        model = LampModel.from_bert(model_config)
        start = None if request.init_from is None else warm_start(Path(request.init_from), model_config)
        if start is not None:
            model.load_state_dict(start.state)  # a resumed run then loads its checkpoint over it
        encoder = FrozenMotionEncoder(vq.model).to(device)
        source_state = {k: v.detach().clone() for k, v in vq.model.state_dict().items()}
        run = RunDirectory(request.out_dir)
        trainer = Trainer(
            run=run,
            model=model,
            train=preset.train,
            dataset=train_set,
            collate_fn=PairCollator(model.tokenizer, model_config.max_text_tokens, keys),
            step_fn=make_step_fn(encoder),
            device=device,
            seed=request.seed,
            context=context,
            progress=request.progress,
        )
        _prepare_run(
            run,
            request,
            _run_config(request, preset, reader, vq, vq.weights, model_config, start),
            vq.normalizer,
            context,
        )

        best = _read_best(run) if request.resume else None
        # The shared trainer has no validation hook: train in chunks of `validate_every` steps,
        # each continuing bit-exactly from the previous chunk's checkpoint.
        start = time.monotonic()
        deadline = None if request.max_minutes is None else start + 60 * request.max_minutes
        user_limit = min(request.max_steps or preset.train.total_steps, preset.train.total_steps)
        resume = request.resume
        step = first_step = current_step(run) if resume else 0

        def due(at: int) -> bool:  # the validation schedule; an early stop (time, Ctrl-C) is not on it
            return at > 0 and (at % preset.validate_every == 0 or at >= user_limit)

        validated = _validated_steps(run) if resume else set()
        if resume and val_set is not None and due(step) and step not in validated:
            # killed while validating this checkpoint: validate it now, as the uninterrupted run did
            trainer.max_steps, trainer.max_minutes = step, None
            trainer.fit(resume=True)  # loads the checkpoint; no step is taken
            best = _validate_and_keep_best(run, trainer, encoder, val_set, device, keys, best, context)
            validated.add(step)
        while True:
            target = min(user_limit, (step // preset.validate_every + 1) * preset.validate_every)
            trainer.max_steps = target
            trainer.max_minutes = None if deadline is None else max((deadline - time.monotonic()) / 60, 1e-3)
            result = trainer.fit(resume=resume)
            resume, step = True, result.step
            if val_set is not None and due(result.step) and result.step not in validated:
                best = _validate_and_keep_best(run, trainer, encoder, val_set, device, keys, best, context)
                validated.add(result.step)
            if result.stop_reason != "max_steps" or result.step >= user_limit:
                break
        for name, value in vq.model.state_dict().items():
            if not torch.equal(value, source_state[name]):
                raise RuntimeError(f"the frozen VQ-VAE changed during training ({name}); this is a bug")
        elapsed = time.monotonic() - start
        steps_per_s = (result.step - first_step) / elapsed if elapsed > 0 else 0.0
        if context.is_main:
            print(
                f"lamp: {result.step - first_step} steps in {elapsed / 60:.1f} min ({steps_per_s:.3f} steps/s)",
                flush=True,
            )
        return LampTrainResult(
            step=result.step,
            stop_reason=result.stop_reason,
            checkpoint=result.checkpoint,
            best=best,
            steps_per_s=steps_per_s,
        )
    finally:
        shutdown_distributed()


def _validated_steps(run: RunDirectory) -> set[int]:
    return {int(record["step"]) for record in run.read_metrics() if "val_score" in record}


def _read_best(run: RunDirectory) -> dict | None:
    """The record of the best weights, from the weights file itself (written with them in one
    replace; best.json is its copy for people), else best.json of runs from before that."""
    weights = run.path / BEST_WEIGHTS
    if weights.is_file():
        from safetensors import safe_open

        with safe_open(str(weights), framework="pt") as handle:
            stored = (handle.metadata() or {}).get(BEST_METADATA_KEY)
        if stored is not None:
            return json.loads(stored)
    path = run.path / BEST_RECORD
    return json.loads(path.read_text()) if path.is_file() else None


def _validate_and_keep_best(run, trainer, encoder, val_set, device, keys, best, context) -> dict | None:
    model = unwrap_model(trainer.model)
    figures = validate(model, encoder, val_set, device, keys)
    record = {"step": trainer.step, "score": figures["score"], "validation": figures}
    if context.is_main:
        if best is None or figures["score"] > best["score"]:
            tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
            tmp = run.path / f".{BEST_WEIGHTS}.tmp"
            # the record travels inside the weights file: a kill can never pair new weights with an old record
            save_file(tensors, str(tmp), metadata={BEST_METADATA_KEY: json.dumps(record)})
            os.replace(tmp, run.path / BEST_WEIGHTS)
            atomic_write_json(run.path / BEST_RECORD, record)
            best = record
        # last: a run killed before this line validates the step again when resumed
        run.append_metrics(
            {
                "step": trainer.step,
                "val_score": figures["score"],
                "val_t2m_R@1": figures["full"]["t2m"]["R@1"],
                "val_m2t_R@1": figures["full"]["m2t"]["R@1"],
            }
        )
        print(
            f"validation at step {trainer.step}: score {figures['score']:.3f} (best {best['score']:.3f} "
            f"at step {best['step']})",
            flush=True,
        )
    context.barrier()
    return best


# -- loading a trained run ------------------------------------------------------------------------
@dataclass
class TrainedLamp:
    model: LampModel
    encoder: FrozenMotionEncoder
    normalizer: Normalizer
    config: dict
    weights: Path


def load_lamp(path: str | os.PathLike, device: torch.device | str = "cpu", vq_dir: str | None = None) -> TrainedLamp:
    """A LaMP run (`load_lamp_run`, optionally on another VQ run) or a bundle (`load_lamp_bundle`)."""
    if is_bundle(path, run_only=vq_dir, refusal="--vq applies to a LaMP run; a bundle encodes with its own VQ"):
        return load_lamp_bundle(path, device)
    return load_lamp_run(path, device, vq_dir=vq_dir)


def load_lamp_bundle(bundle_dir: str | os.PathLike, device: torch.device | str = "cpu") -> TrainedLamp:
    """A bundle's LaMP on the bundle's frozen VQ encoder (what users run), for evaluating a bundle
    without the runs it was written from."""
    from backend.bundle import load_bundle, load_lamp_model, load_vq_model

    bundle = load_bundle(bundle_dir)
    stage = bundle.stages["lamp"]
    encoder = FrozenMotionEncoder(load_vq_model(bundle, device)).to(device)
    return TrainedLamp(
        model=load_lamp_model(bundle, device),
        encoder=encoder,
        normalizer=bundle.normalizer(),
        config=bundle.stage_run_config(STAGE),
        weights=Path(stage.weights),
    )


def check_vq_matches(vq, recorded_sha256: str) -> None:
    """The VQ run a later stage was trained on, or a decoder refinement of it (`vq --refine`): same
    encoder and codebook, so the same codes. Raises ValueError otherwise."""
    from backend.models.vqvae import stand_in_problem

    problem = stand_in_problem(recorded_sha256, sha256_file(vq.weights), vq.config.get("refines"), vq.model.state_dict)
    if problem == "other weights":
        raise ValueError(
            f"{vq.weights} is not the VQ-VAE this run was trained with (SHA-256 differs), nor a "
            "decoder refinement of it"
        )
    if problem is not None:
        raise ValueError(f"{vq.weights}: a refinement whose encoder or codebook differs from its source")


def load_lamp_run(
    run_dir: str | os.PathLike, device: torch.device | str = "cpu", vq_dir: str | None = None, which: str = "best"
) -> TrainedLamp:
    """A LaMP run's model (best.safetensors, else model.safetensors, else the newest checkpoint) and
    the frozen encoder of the VQ run it was trained on (`vq_dir` overrides the recorded path)."""
    run, config = open_run(run_dir, STAGE)
    vq = load_vq_run(vq_dir or config["builds_on"]["vq"], device)
    check_vq_matches(vq, config["builds_on"]["vq_weights_sha256"])
    model = LampModel.from_bert(LampConfig.from_dict(config["model"]))
    candidates = ([run.path / BEST_WEIGHTS] if which == "best" else []) + [run.model_path]
    state, weights = trained_state(run, candidates, missing=f"no weights ({BEST_WEIGHTS}, {run.model_path.name})")
    model.load_state_dict(state)
    model.to(device).eval()
    return TrainedLamp(
        model=model,
        encoder=FrozenMotionEncoder(vq.model).to(device),
        normalizer=run_normalizer(run, config),
        config=config,
        weights=Path(weights),
    )
