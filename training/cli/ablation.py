"""`python -m training ablation {t2m,lamp} ...`: the paper's Table 6 (the T2M condition) and Table 5
(LaMP's objectives) on our data (training.ablation)."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.ablation import LAMP_ROWS, T2M_ROWS

    parser.add_argument(
        "target", choices=["t2m", "lamp"], help="t2m: Table 6, the T2M condition; lamp: Table 5, LaMP's objectives"
    )
    parser.add_argument("--data", required=True, help="corpus folder (HumanML3D layout)")
    parser.add_argument("--vq", required=True, help="the frozen VQ run (a decoder-refined run is fine)")
    parser.add_argument("--lamp", default=None, help="t2m: the frozen LaMP run every row conditions on")
    parser.add_argument("--evaluator", default=None, help="lamp: the LaMP run that judges every row (the bundle's)")
    parser.add_argument("--work", required=True, help="folder for the rows' runs (resumed when present)")
    parser.add_argument("--json", dest="json_path", required=True, help="where to write the rows' figures")
    parser.add_argument("--steps", type=int, default=1000, help="T2M training steps of every row (default 1000)")
    parser.add_argument(
        "--lamp-steps", type=int, default=200, help="lamp: LaMP training steps of every row (default 200)"
    )
    parser.add_argument("--preset", default="small")
    parser.add_argument("--repeats", type=int, default=3, help="evaluation repeats (default 3)")
    parser.add_argument("--max-prompts", type=int, default=256, help="test prompts per repeat (default 256)")
    parser.add_argument(
        "--rows",
        nargs="+",
        default=None,
        help=f"rows to run (default all; t2m: {' '.join(r.key for r in T2M_ROWS)}; "
        f"lamp: {' '.join(r.key for r in LAMP_ROWS)})",
    )
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="stop training after this many minutes; the same command later continues",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")


def run(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from training.ablation import (
        LAMP_ROWS,
        T2M_ROWS,
        LampAblationRequest,
        T2MAblationRequest,
        run_lamp_ablation,
        run_t2m_ablation,
        write_ablation,
    )
    from training.data import DataError
    from training.infra import CheckpointError

    if args.repeats < 1:
        raise UserError("--repeats must be at least 1")
    common = dict(
        data_dir=Path(args.data),
        vq_dir=Path(args.vq),
        work_dir=Path(args.work),
        preset=args.preset,
        repeats=args.repeats,
        max_prompts=args.max_prompts,
        seed=args.seed,
        device=args.device,
        max_minutes=args.max_minutes,
    )
    say = lambda message: print(message, flush=True)  # noqa: E731
    try:
        if args.target == "t2m":
            if not args.lamp:
                raise UserError("ablation t2m needs --lamp RUN (the LaMP every row conditions on)")
            rows = tuple(args.rows or [row.key for row in T2M_ROWS])
            result = run_t2m_ablation(
                T2MAblationRequest(lamp_dir=Path(args.lamp), steps=args.steps, rows=rows, **common), progress=say
            )
        else:
            if not args.evaluator:
                raise UserError("ablation lamp needs --evaluator RUN (the LaMP run that judges every row)")
            rows = tuple(args.rows or [row.key for row in LAMP_ROWS])
            result = run_lamp_ablation(
                LampAblationRequest(
                    evaluator_dir=Path(args.evaluator),
                    lamp_steps=args.lamp_steps,
                    t2m_steps=args.steps,
                    rows=rows,
                    **common,
                ),
                progress=say,
            )
    except (DataError, CheckpointError, BertFolderError, ValueError) as error:
        raise UserError(str(error)) from None
    if not result["complete"]:
        why = "interrupted" if args.max_minutes is None else f"after --max-minutes {args.max_minutes:g}"
        print(
            f"stopped at row {result['stopped_at']!r} ({why}); run the same command again to continue "
            f"({args.json_path} is written once every row is done)"
        )
        return 0
    print(write_ablation(args.json_path, result))
    return 0
