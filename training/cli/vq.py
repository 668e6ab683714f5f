"""`python -m training vq`: train the motion VQ-VAE (Stage 1). Works under torchrun for several GPUs."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError, training_exit_code

PRESET_NAMES = ("small", "session", "paper")  # training.stages.vq.PRESETS (kept here so --help needs no torch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.infra.arguments import add_training_arguments

    add_training_arguments(parser, PRESET_NAMES)
    parser.add_argument(
        "--refine",
        metavar="RUN",
        default=None,
        help="train only the decoder of this finished VQ run further; its encoder and codebook "
        "(and so every stage built on its codes) stay exactly as they are",
    )


def run(args: argparse.Namespace) -> int:
    from training.data import DataError
    from training.infra import CheckpointError
    from training.stages.vq import VQRunRequest, train_vq

    request = VQRunRequest(
        data_dir=Path(args.data),
        out_dir=Path(args.out),
        preset=args.preset,
        resume=args.resume,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
        refine=Path(args.refine) if args.refine else None,
    )
    try:
        result = train_vq(request)
    except (DataError, CheckpointError, FileExistsError, ValueError) as error:
        raise UserError(str(error)) from None
    print(f"{result.stop_reason} at step {result.step}: {Path(args.out) / 'model.safetensors'}")
    return training_exit_code(result.stop_reason)
