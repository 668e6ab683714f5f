"""`python -m training m2t`: LaMP-M2T motion captioning (Stage 4): a LoRA-adapted causal LLM behind the
frozen LaMP model's query outputs."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError

PRESET_NAMES = ("small", "paper")  # training.stages.m2t.PRESETS (kept here so --help needs no torch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.infra.arguments import add_training_arguments

    add_training_arguments(parser, PRESET_NAMES)
    parser.add_argument("--lamp", required=True, help="run directory of the trained Stage 2 LaMP model")
    parser.add_argument("--vq", default=None, help="VQ run to use instead of the one the LaMP run records")
    parser.add_argument("--llm", default=None,
                        help="causal LM: a local Hugging Face folder or a .gguf file (default for 'small': the "
                             "packaged SmolLM2-135M-Instruct; 'paper' needs OPT-2.7b here)")
    parser.add_argument("--cache-dir", default=None,
                        help="where converted GGUF models are kept (default: $LAMP_CACHE_DIR, else "
                             "$XDG_CACHE_HOME/lamp-blender, else ~/.cache/lamp-blender)")


def run(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from backend.models.llm import LLMSourceError
    from training.data import DataError
    from training.infra import CheckpointError
    from training.stages.m2t import M2TRunRequest, train_m2t

    request = M2TRunRequest(
        data_dir=Path(args.data), lamp_dir=Path(args.lamp), out_dir=Path(args.out), llm=args.llm,
        vq_dir=Path(args.vq) if args.vq else None, preset=args.preset, resume=args.resume,
        max_steps=args.max_steps, max_minutes=args.max_minutes, seed=args.seed, device=args.device,
        progress=not args.no_progress, cache_dir=args.cache_dir,
    )
    try:
        result = train_m2t(request)
    except (DataError, CheckpointError, BertFolderError, LLMSourceError, FileExistsError, ValueError) as error:
        raise UserError(str(error)) from None
    print(f"{result.stop_reason} at step {result.step} ({result.steps_per_s:.3f} steps/s, "
          f"{result.train_pairs} caption pairs): {Path(args.out)}")
    return 0
