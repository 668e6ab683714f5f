"""`python -m training calibrate`: choose a bundle's "the model may not know this motion" and "no
close match" thresholds on held-out data (training.eval.calibration) and write them into the bundle
as evaluation/calibration.json, where the backend reads them (backend.calibration). Run it again
whenever the bundle is retrained (the pipeline's `calibrate` step does)."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from backend.calibration import DEFAULT_MAX_FALSE_ALARM
    from training.eval.calibration import CalibrationConfig

    defaults = CalibrationConfig()
    parser.add_argument("--bundle", required=True, help="the bundle folder to calibrate (e.g. models/default)")
    parser.add_argument(
        "--data",
        required=True,
        help="the bundle's data folder (HumanML3D layout); its held-out split's prompts are the in-domain set",
    )
    parser.add_argument("--split", default=defaults.split, help=f"held-out split (default {defaults.split})")
    parser.add_argument(
        "--samples",
        type=int,
        default=defaults.samples,
        help=f"generations per prompt, seeds seed, seed + 1, ... (default {defaults.samples})",
    )
    parser.add_argument("--seed", type=int, default=defaults.seed, help=f"first seed (default {defaults.seed})")
    parser.add_argument(
        "--max-false-alarm",
        type=float,
        default=DEFAULT_MAX_FALSE_ALARM,
        help=f"the most in-domain motions a threshold may warn about (default {DEFAULT_MAX_FALSE_ALARM:g})",
    )
    parser.add_argument(
        "--max-prompts",
        type=int,
        default=None,
        help="at most this many in-domain prompts (default: every one the checkers read)",
    )
    parser.add_argument(
        "--check-samples",
        type=int,
        default=defaults.check_samples,
        help="fresh seeds per prompt the chosen threshold is checked on, 0 for none (default "
        f"{defaults.check_samples})",
    )
    parser.add_argument(
        "--lengths",
        default=",".join(_length_text(x) for x in defaults.lengths),
        help="lengths each prompt is generated at, comma-separated seconds or 'estimated' (the "
        "bundle's length estimate; default "
        + ",".join(_length_text(x) for x in defaults.lengths)
        + ": the batch's default and the panel's default Seconds)",
    )
    parser.add_argument("--json", dest="json_path", default=None, help="also write the record to this JSON file")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda", "mps"), default="auto")


def _length_text(seconds: float | None) -> str:
    return "estimated" if seconds is None else f"{seconds:g}"


def parse_lengths(text: str) -> tuple[float | None, ...]:
    """'estimated,4' -> (None, 4.0); UserError naming a part that is neither."""
    lengths = []
    for part in (p.strip() for p in text.split(",")):
        if part == "estimated":
            lengths.append(None)
            continue
        try:
            lengths.append(float(part))
        except ValueError:
            raise UserError(f"--lengths: {part!r} is neither a number of seconds nor 'estimated'") from None
    return tuple(lengths)


def run(args: argparse.Namespace) -> int:
    from backend.bundle import BundleError, is_bundle_dir
    from backend.calibration import read_calibration, write_calibration
    from backend.files import atomic_write_text, unwritable_file_reason
    from backend.service.engine import Engine
    from training.data import DataError
    from training.eval.calibration import CalibrationConfig, calibrate, markdown

    if not is_bundle_dir(args.bundle):
        raise UserError(f"--bundle {args.bundle}: not a bundle (no manifest.json)")
    if not (Path(args.data) / "new_joint_vecs").is_dir():
        raise UserError(f"--data {args.data}: not a HumanML3D-layout data folder (no new_joint_vecs/)")
    if args.json_path is not None and unwritable_file_reason(args.json_path) is not None:
        raise UserError(f"--json {args.json_path}: {unwritable_file_reason(args.json_path)}")
    config = CalibrationConfig(
        split=args.split,
        samples=args.samples,
        seed=args.seed,
        max_false_alarm=args.max_false_alarm,
        max_prompts=args.max_prompts,
        check_samples=args.check_samples,
        lengths=parse_lengths(args.lengths),
    )
    try:
        config.validate()
        engine = Engine(args.bundle, device=args.device, batching=False)
        try:
            record = calibrate(engine, args.data, config, progress=lambda message: print(message, flush=True))
        finally:
            engine.close()
    except (BundleError, DataError, ValueError) as error:
        raise UserError(str(error)) from None
    path = write_calibration(args.bundle, record)
    print(markdown(record))
    state = read_calibration(engine.bundle)  # what the backend will read: the record must load back
    print(f"wrote {path} (match threshold {state.match_threshold}, search threshold {state.search_threshold})")
    if args.json_path:  # the same bytes: the pipeline copies this file back into the bundle's evaluation/
        atomic_write_text(Path(args.json_path), path.read_text(encoding="utf-8"))
        print(f"wrote {args.json_path}")
    return 0
