"""`python -m training guidance`: choose a trained T2M run's default classifier-free guidance on a
validation split and write it into the run (guidance.json), where loading the run and writing a
bundle find it."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, help="a trained T2M run directory")
    parser.add_argument("--data", required=True, help="data folder in the HumanML3D layout")
    parser.add_argument(
        "--split",
        default="val",
        help="split the values are measured on (default: val; never the test split the model is reported on)",
    )
    parser.add_argument(
        "--values", default="0,1,2,4", help="guidance values (eq. 4's a) to compare, comma-separated (default 0,1,2,4)"
    )
    parser.add_argument("--repeats", type=int, default=3, help="draws of the prompts per value (default 3)")
    parser.add_argument("--max-prompts", type=int, default=256, help="at most this many prompts per draw (default 256)")
    parser.add_argument("--vq", default=None, help="decode with this VQ run (a decoder refinement of the recorded one)")
    parser.add_argument("--json", dest="json_path", default=None, help="also write the figures to this JSON file")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda", "mps"), default="auto")


def run(args: argparse.Namespace) -> int:
    from training.cli.eval import open_eval_data
    from training.data import DataError, EvalTextMotionDataset
    from training.eval.guidance import choose_guidance, guidance_table, parse_guidance_values, write_guidance_choice
    from training.guidance_choice import GUIDANCE_FILE
    from training.infra import CheckpointError, resolve_device
    from training.infra.files import atomic_write_json
    from training.stages.t2m import load_t2m_run

    if args.repeats < 1 or args.max_prompts < 2:
        raise UserError("--repeats must be >= 1 and --max-prompts >= 2")
    try:
        values = parse_guidance_values(args.values)
        if args.split == "test":
            raise ValueError(
                "choosing the guidance on the test split would tune the model on its own report: use --split val"
            )
        device = resolve_device(args.device)
        trained = load_t2m_run(args.run, device, vq_dir=args.vq)
        reader = open_eval_data(args.data, args.split, trained.config["data"]["skeleton"])
        dataset = EvalTextMotionDataset(
            reader,
            args.split,
            seed=0,
            normalizer=trained.lamp.normalizer,
            max_length=int(trained.config.get("max_frames", 196)),
        )
        choice = choose_guidance(
            trained,
            dataset,
            values,
            repeats=args.repeats,
            max_prompts=args.max_prompts,
            progress=lambda message: print(message, flush=True),
        )
    except (DataError, CheckpointError, ValueError) as error:
        raise UserError(str(error)) from None
    record = write_guidance_choice(args.run, trained.weights, args.split, choice)
    print("\n".join(guidance_table(record)))
    print(f"default guidance {choice['guidance']:g}: {Path(args.run) / GUIDANCE_FILE}")
    if args.json_path:
        atomic_write_json(Path(args.json_path), record)
        print(f"wrote {args.json_path}")
    return 0
