"""`python -m training lamp`: LaMP language-motion pretraining (Stage 2) on a frozen Stage 1 VQ-VAE.
Works under torchrun for several GPUs."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError, training_exit_code

PRESET_NAMES = ("small", "session", "paper")  # training.stages.lamp.PRESETS (kept here so --help needs no torch)
LOSS_NAMES = ("contrastive", "matching", "text_generation", "motion_generation")  # backend.models.lamp's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.infra.arguments import add_training_arguments

    add_training_arguments(parser, PRESET_NAMES)
    parser.add_argument("--vq", required=True, help="run directory of the trained Stage 1 VQ-VAE")
    parser.add_argument(
        "--bert",
        default=None,
        help="local Hugging Face BERT folder (default: the preset's; small uses the packaged "
        "all-MiniLM-L6-v2, paper needs a BERT-base folder)",
    )
    parser.add_argument(
        "--init-from",
        default=None,
        metavar="BUNDLE",
        help="start from this bundle's LaMP instead of the BERT's weights (same shape and BERT): "
        "continued pretraining on new data, e.g. real motion added to the corpus the bundle learned",
    )
    parser.add_argument(
        "--losses",
        default=",".join(LOSS_NAMES),
        help="comma-separated objectives to train, for ablations (default: all four: " + ", ".join(LOSS_NAMES) + ")",
    )
    parser.add_argument(
        "--matching-warmup",
        type=int,
        default=None,
        metavar="STEPS",
        help="train the matching objective alone for the first STEPS steps, then all of them "
        "(default: the preset's; 0 = the paper's schedule)",
    )


def losses_overrides(text: str) -> dict[str, float]:
    """`--losses` -> preset overrides that switch the unlisted objectives off (weight 0)."""
    chosen = [name.strip() for name in text.split(",") if name.strip()]
    unknown = sorted(set(chosen) - set(LOSS_NAMES))
    if unknown or not chosen:
        raise UserError(f"--losses: unknown or empty {unknown or text!r}; choose from {', '.join(LOSS_NAMES)}")
    overrides = {f"model.{name}_weight": 0.0 for name in LOSS_NAMES if name not in chosen}
    if "matching" not in chosen:
        overrides["model.matching_warmup_steps"] = 0  # nothing to warm up
    return overrides


def training_overrides(args: argparse.Namespace) -> dict[str, float]:
    """`--losses` and `--matching-warmup` -> preset overrides."""
    overrides = losses_overrides(args.losses)
    if args.matching_warmup is not None:
        if args.matching_warmup < 0:
            raise UserError(f"--matching-warmup must be >= 0; got {args.matching_warmup}")
        if args.matching_warmup > 0 and "model.matching_weight" in overrides:
            raise UserError("--matching-warmup needs the matching objective in --losses")
        overrides["model.matching_warmup_steps"] = args.matching_warmup
    return overrides


def run(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from training.data import DataError
    from training.infra import CheckpointError
    from training.stages.lamp import LampRunRequest, train_lamp

    request = LampRunRequest(
        data_dir=Path(args.data),
        vq_dir=Path(args.vq),
        out_dir=Path(args.out),
        preset=args.preset,
        resume=args.resume,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
        bert_path=args.bert,
        overrides=training_overrides(args),
        init_from=None if args.init_from is None else Path(args.init_from),
    )
    try:
        result = train_lamp(request)
    except (DataError, CheckpointError, BertFolderError, FileExistsError, ValueError) as error:
        raise UserError(str(error)) from None
    best = (
        ""
        if result.best is None
        else f"; best validation score {result.best['score']:.3f} at step {result.best['step']}"
    )
    print(f"{result.stop_reason} at step {result.step} ({result.steps_per_s:.3f} steps/s){best}: {Path(args.out)}")
    return training_exit_code(result.stop_reason)
