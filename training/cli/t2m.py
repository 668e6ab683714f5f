"""`python -m training t2m`: LaMP-T2M masked token transformer (Stage 3) on a frozen VQ-VAE and LaMP,
then its length estimator."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError, training_exit_code

PRESET_NAMES = ("small", "session", "paper")  # training.stages.t2m.PRESETS (kept here so --help needs no torch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.infra.arguments import add_training_arguments

    add_training_arguments(parser, PRESET_NAMES)
    parser.add_argument("--vq", required=True, help="run directory of the trained Stage 1 VQ-VAE")
    parser.add_argument("--lamp", required=True, help="run directory of the trained Stage 2 LaMP model")
    parser.add_argument(
        "--init-from",
        default=None,
        metavar="BUNDLE",
        help="start from this bundle's (or T2M run's) transformer instead of random weights: same "
        "shape, and a VQ-VAE with the same encoder and codebook (a refined decoder may differ)",
    )
    parser.add_argument(
        "--condition",
        choices=("pooled", "queries"),
        default=None,
        help="text condition: the mean of LaMP's query outputs as one prefix token (default), "
        "or all query outputs as prefix tokens",
    )
    parser.add_argument(
        "--text-tokens",
        type=int,
        default=None,
        metavar="N",
        help="also put the caption's first N LaMP token states in the prefix, in order "
        "(beyond the paper; default the preset's)",
    )
    parser.add_argument(
        "--count-tokens",
        type=int,
        default=None,
        metavar="N",
        help="take the caption's first N counts ('five times', '7 steps') out of its words and "
        "give them to the model as numbers (beyond the paper; default the preset's)",
    )
    parser.add_argument(
        "--positions-from-end",
        choices=("on", "off"),
        default=None,
        help="embed each code position's distance to the clip's end too, so a causal model "
        "knows the length it paces to (beyond the paper; default the preset's)",
    )
    parser.add_argument(
        "--total-steps", type=int, default=None, metavar="N", help="length of the lr schedule (default the preset's)"
    )
    parser.add_argument(
        "--compositions",
        type=int,
        default=None,
        metavar="N",
        help="add N synthetic compositions of two training clips, captioned 'A, then B', "
        "never in a held-out order (beyond the paper; default the preset's)",
    )
    parser.add_argument(
        "--retimed",
        type=int,
        default=None,
        metavar="N",
        help="add N copies of training clips played up to 25%% faster or slower, so that an "
        "action's count is read from the caption, not the length; clips with a gait are "
        "never retimed when the data has generator keys (beyond the paper; default the "
        "preset's)",
    )


def run(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from training.data import DataError
    from training.infra import CheckpointError
    from training.stages.t2m import T2MRunRequest, train_t2m

    positions_from_end = None if args.positions_from_end is None else args.positions_from_end == "on"
    overrides = {
        key: value
        for key, value in (
            ("model.condition_mode", args.condition),
            ("model.text_tokens", args.text_tokens),
            ("model.count_tokens", args.count_tokens),
            ("model.positions_from_end", positions_from_end),
            ("train.total_steps", args.total_steps),
            ("compositions", args.compositions),
            ("retimed", args.retimed),
        )
        if value is not None
    }
    request = T2MRunRequest(
        data_dir=Path(args.data),
        vq_dir=Path(args.vq),
        lamp_dir=Path(args.lamp),
        out_dir=Path(args.out),
        preset=args.preset,
        resume=args.resume,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
        overrides=overrides,
        init_from=None if args.init_from is None else Path(args.init_from),
    )
    try:
        result = train_t2m(request)
    except (DataError, CheckpointError, BertFolderError, FileExistsError, ValueError) as error:
        raise UserError(str(error)) from None
    length = result.length_estimator
    note = ""
    if length and "mae_tokens" in length:
        note = (
            f"; length estimator {length['split']} error {length['mae_tokens']:.2f} tokens "
            f"(train mean: {length['mean_baseline_mae_tokens']:.2f})"
        )
    print(f"{result.stop_reason} at step {result.step}{note}: {Path(args.out)}")
    return training_exit_code(result.stop_reason)
