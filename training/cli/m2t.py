"""`python -m training m2t`: LaMP-M2T motion captioning (Stage 4): a LoRA-adapted causal LLM behind the
frozen LaMP model's query outputs."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError, training_exit_code

PRESET_NAMES = ("small", "session", "paper")  # training.stages.m2t.PRESETS (kept here so --help needs no torch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.infra.arguments import add_training_arguments

    add_training_arguments(parser, PRESET_NAMES)
    parser.add_argument("--lamp", required=True, help="run directory of the trained Stage 2 LaMP model")
    parser.add_argument("--vq", default=None, help="VQ run to use instead of the one the LaMP run records")
    parser.add_argument(
        "--llm",
        default=None,
        help="causal LM: a local Hugging Face folder or a .gguf file (default for 'small': the "
        "packaged SmolLM2-135M-Instruct; 'paper' needs OPT-2.7b here)",
    )
    parser.add_argument(
        "--cache-dir",
        default=None,
        help="where converted GGUF models are kept (default: $LAMP_CACHE_DIR, else "
        "$XDG_CACHE_HOME/lamp-blender, else ~/.cache/lamp-blender)",
    )
    parser.add_argument(
        "--motion-token-stride",
        type=int,
        default=None,
        metavar="K",
        help="put the VQ encoder's tokens, averaged over windows of K, behind the queries in "
        "the prefix; 0 = the queries alone, as the paper (default the preset's)",
    )
    parser.add_argument(
        "--motion-projector-layers",
        type=int,
        default=None,
        metavar="N",
        help="linear layers mapping the VQ tokens into the LLM (1 or 2; default the preset's)",
    )
    parser.add_argument(
        "--total-steps", type=int, default=None, metavar="N", help="length of the lr schedule (default the preset's)"
    )
    parser.add_argument(
        "--oversample-long-captions",
        action="store_true",
        help="train on each caption round(words / median words) times, 1 to 3, so clips of "
        "several actions weigh more (beyond the paper)",
    )
    parser.add_argument(
        "--compositions",
        type=int,
        default=None,
        metavar="N",
        help="add N synthetic compositions of two training clips, each with two captions joined "
        "as 'A, then B', never in a held-out order (beyond the paper; default the preset's)",
    )


def run(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from backend.models.llm import LLMSourceError
    from training.data import DataError
    from training.infra import CheckpointError
    from training.stages.m2t import M2TRunRequest, train_m2t

    overrides = {
        key: value
        for key, value in (
            ("model.motion_token_stride", args.motion_token_stride),
            ("model.motion_projector_layers", args.motion_projector_layers),
            ("train.total_steps", args.total_steps),
            ("oversample_long_captions", True if args.oversample_long_captions else None),
            ("compositions", args.compositions),
        )
        if value is not None
    }
    request = M2TRunRequest(
        data_dir=Path(args.data),
        lamp_dir=Path(args.lamp),
        out_dir=Path(args.out),
        llm=args.llm,
        vq_dir=Path(args.vq) if args.vq else None,
        preset=args.preset,
        resume=args.resume,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
        cache_dir=args.cache_dir,
        overrides=overrides,
    )
    try:
        result = train_m2t(request)
    except (DataError, CheckpointError, BertFolderError, LLMSourceError, FileExistsError, ValueError) as error:
        raise UserError(str(error)) from None
    print(
        f"{result.stop_reason} at step {result.step} ({result.steps_per_s:.3f} steps/s, "
        f"{result.train_pairs} caption pairs): {Path(args.out)}"
    )
    return training_exit_code(result.stop_reason)
