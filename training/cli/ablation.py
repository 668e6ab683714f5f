"""`python -m training ablation t2m ...`: the Table 6 ablation of the T2M condition (training.ablation)."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from training.ablation import T2M_ROWS

    parser.add_argument("target", choices=["t2m"], help="which ablation (t2m: the paper's Table 6)")
    parser.add_argument("--data", required=True, help="corpus folder (HumanML3D layout)")
    parser.add_argument("--vq", required=True, help="the frozen VQ run (a decoder-refined run is fine)")
    parser.add_argument("--lamp", required=True, help="the frozen LaMP run")
    parser.add_argument("--work", required=True, help="folder for the rows' runs (resumed when present)")
    parser.add_argument("--json", dest="json_path", required=True, help="where to write the rows' figures")
    parser.add_argument("--steps", type=int, default=1000, help="training steps of every row (default 1000)")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--repeats", type=int, default=3, help="evaluation repeats (default 3)")
    parser.add_argument("--max-prompts", type=int, default=256, help="test prompts per repeat (default 256)")
    parser.add_argument("--rows", nargs="+", default=[row.key for row in T2M_ROWS],
                        help=f"rows to run (default all: {' '.join(row.key for row in T2M_ROWS)})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")


def run(args: argparse.Namespace) -> int:
    from backend.models.lamp import BertFolderError
    from training.ablation import T2MAblationRequest, run_t2m_ablation, write_ablation
    from training.data import DataError
    from training.infra import CheckpointError

    if args.repeats < 1:
        raise UserError("--repeats must be at least 1")
    request = T2MAblationRequest(
        data_dir=Path(args.data), vq_dir=Path(args.vq), lamp_dir=Path(args.lamp), work_dir=Path(args.work),
        steps=args.steps, preset=args.preset, repeats=args.repeats, max_prompts=args.max_prompts,
        seed=args.seed, device=args.device, rows=tuple(args.rows))
    try:
        result = run_t2m_ablation(request, progress=lambda message: print(message, flush=True))
    except (DataError, CheckpointError, BertFolderError, ValueError) as error:
        raise UserError(str(error)) from None
    print(write_ablation(args.json_path, result))
    return 0
