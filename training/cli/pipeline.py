"""`python -m training pipeline`: corpus, the four stages, their evaluations and the bundle, in one command."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.pipeline import STEPS  # light: no torch

    parser.add_argument(
        "--data",
        required=True,
        action="append",
        metavar="DIR[:WEIGHT]",
        help="data folder in the HumanML3D layout; the embedded corpus is generated there when it "
        "holds no data. Give it several times to train on several folders merged (into "
        "<work>/data), each with a sampling weight for its train clips (default 1); a "
        "folder holding the Bandai Namco Research Motion Dataset as published is converted",
    )
    parser.add_argument("--out", required=True, help="bundle folder to write (e.g. models/default)")
    parser.add_argument(
        "--work",
        default=None,
        help="folder for the stage runs, evaluations and the pipeline's record (default: runs/pipeline-<bundle name>)",
    )
    parser.add_argument("--resume", action="store_true", help="skip finished steps and continue an interrupted one")
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="STEP",
        help=f"run only these steps ({' '.join(step.name for step in STEPS)})",
    )
    parser.add_argument(
        "--redo",
        nargs="+",
        default=None,
        metavar="STEP",
        help="with --resume: run these steps again, and every step that reads their output "
        "(earlier runs are kept beside, renamed *.replaced-<time>)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the corpus and every stage (default 0)")
    parser.add_argument("--motions", type=int, default=1000, help="corpus size when it is generated (default 1000)")
    parser.add_argument("--skeleton", choices=("t2m", "kit"), default="t2m", help="skeleton of a generated corpus")
    parser.add_argument(
        "--preset",
        choices=("small", "session", "paper", "mixed"),  # training.pipeline.STAGE_PRESETS (no torch here)
        default="small",
        help="the stages' presets: small, session or paper in every stage (session: the small models "
        "on a shorter schedule, so the whole pipeline fits one working session on 2 CPU cores), or "
        "mixed (the default bundle's: session VQ-VAE and captioner, small LaMP and T2M)",
    )
    parser.add_argument(
        "--lamp-init",
        default=None,
        metavar="BUNDLE",
        help="start the LaMP stage from this bundle's (or LaMP run's) LaMP, e.g. a procedural bundle's when "
        "real data joins its corpus (`lamp --init-from`)",
    )
    parser.add_argument("--llm", default=None, help="the captioner's base LLM (folder or .gguf; default SmolLM2)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda", "mps"), default="auto")
    parser.add_argument("--progress", action="store_true", help="progress bars in the stage trainers")


def run(args: argparse.Namespace) -> int:
    from training.pipeline import STEPS, PipelineConfig, PipelineError, forget_steps, run_pipeline

    names = {step.name for step in STEPS}
    for option in (args.only, args.redo):
        if option and not set(option) <= names:
            raise UserError(f"unknown step(s) {sorted(set(option) - names)}; steps are {[s.name for s in STEPS]}")
    if args.redo and not args.resume:
        raise UserError("--redo changes an earlier pipeline: pass --resume with it")
    bundle = Path(args.out)
    work = Path(args.work) if args.work else Path("runs") / f"pipeline-{bundle.name}"
    if len(args.data) == 1 and ":" not in args.data[0]:
        data_dir, sources = Path(args.data[0]), ()
    else:
        from training.data.mix import parse_source

        try:
            sources = tuple(f"{s.path}:{s.weight:g}" for s in map(parse_source, args.data))
        except ValueError as error:
            raise UserError(str(error)) from None
        data_dir = work / "data"
    config = PipelineConfig(
        data_dir=data_dir,
        bundle_dir=bundle,
        work_dir=work,
        resume=args.resume,
        sources=sources,
        seed=args.seed,
        motions=args.motions,
        skeleton=args.skeleton,
        preset=args.preset,
        device=args.device,
        llm=args.llm,
        lamp_init=None if args.lamp_init is None else str(Path(args.lamp_init).resolve()),
        progress=args.progress,
    )
    try:
        if args.redo:
            forget_steps(config, tuple(args.redo))
        state = run_pipeline(config, only=tuple(args.only) if args.only else None)
    except (PipelineError, ValueError, FileExistsError) as error:
        raise UserError(str(error)) from None
    total = sum(step["seconds"] for step in state["steps"].values())
    print(f"pipeline: {len(state['steps'])} steps done ({total / 60:.0f} min of compute in all); bundle {bundle}")
    return 0
