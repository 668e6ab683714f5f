"""Do counts hold at lengths longer than the prompt needs? With and without the count hold.

    nice -n 19 .venv/bin/python benchmarks/counts_eval.py [--bundle models/default] [--seeds 10]
        [--seconds 6,9] [--threads 1] [--json FILE]

Per counted prompt: the length estimator's estimate; the model at that length alone (seeds 0..N-1,
the reference); then at each requested length, today's generation (`Engine.generate(seconds=...)`)
and the count hold (`backend.count_hold.generate_count_hold`), seeds 0..N-1 each. A motion's count is
right when the kinematic counter (backend.motion.counting) counts exactly what the prompt asks for
(a kick with a side: that leg, never the other); the caption checkers (training.eval.caption_checks)
judge the same motion independently. For the hold: whether its end-state tail is still (the
checkers' idle claim on the frames after the first segment) and the motion has the requested length.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

REQUIRED = ("a person jumps twice", "a person claps three times", "a person kicks once with the left leg")
MORE = ("a person jumps once", "a person kicks twice with the right leg")
EXTRA = ("a person claps twice", "a person jumps three times")  # also measured, reported beside


def judge(joints: np.ndarray, prompt: str, fps: float) -> dict:
    from backend.motion.counting import count_action, count_holds
    from backend.prompt_counts import parse_count
    from training.eval.caption_checks import check_caption

    request = parse_count(prompt)
    counted = count_action(joints, request.action, request.side, fps)
    other = None
    if request.action == "kick" and request.side is not None:
        other = count_action(joints, "kick", "right" if request.side == "left" else "left", fps)
    return {
        "count": counted,
        "other_side": other,
        "right": bool(count_holds(joints, request.action, request.count, request.side, fps)),
        "checker": bool(check_caption(joints, prompt, "t2m", fps).passed),
    }


def summary(rows: list[dict]) -> dict:
    n = len(rows)
    return {
        "n": n,
        "count_right": sum(r["right"] for r in rows),
        "checker": sum(r["checker"] for r in rows),
        "both": sum(r["right"] and r["checker"] for r in rows),
        "counts": [r["count"] if r["other_side"] is None else [r["count"], r["other_side"]] for r in rows],
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", default=str(ROOT / "models" / "default"))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--seconds", default="6,9")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--prompts", default=None, help="prompts separated by '|' (default: the issue's and 4 more)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here (atomically)")
    args = parser.parse_args(argv)

    import torch

    from backend.count_hold import estimated_seconds, generate_count_hold
    from backend.service.engine import Engine
    from training.eval.caption_checks import check_caption

    torch.set_num_threads(args.threads)
    engine = Engine(args.bundle, device="cpu", batching=False)
    fps = float(engine.bundle.fps)
    lengths = [float(x) for x in args.seconds.split(",") if x.strip()]
    prompts = args.prompts.split("|") if args.prompts else list(REQUIRED + MORE + EXTRA)
    seeds = range(args.seeds)
    started = time.perf_counter()
    results = []
    print(
        f"{args.seeds} seeds per row; count right = the kinematic counter, checker = the caption checkers, "
        f"both = both agree it is right\n"
    )
    print(f"{'prompt':42s} {'length':>10s}  {'method':9s} {'count right':>11s} {'checker':>8s} {'both':>5s}  counts")
    for prompt in prompts:
        estimate = estimated_seconds(engine, prompt)
        alone = engine.generate([prompt], seconds=estimate, seed=0, samples=args.seeds)[0]
        rows = {"estimate": summary([judge(s.joints, prompt, fps) for s in alone.samples])}
        entry = {"prompt": prompt, "estimated_seconds": estimate, "at_estimate": rows["estimate"], "lengths": []}
        _print(prompt, f"{estimate:g} s est", "model", rows["estimate"])
        for seconds in lengths:
            today = engine.generate([prompt], seconds=seconds, seed=0, samples=args.seeds)[0]
            without = summary([judge(s.joints, prompt, fps) for s in today.samples])
            held, still, exact = [], 0, 0
            for seed in seeds:
                result = generate_count_hold(engine, prompt, seconds, seed=seed)
                held.append(judge(result.joints, prompt, fps))
                exact += len(result.joints) == int(round(seconds * fps / 4)) * 4
                if result.plan.held:
                    tail = result.joints[result.segments[-1]["start"] :]
                    still += check_caption(tail, "a person stands still", "t2m", fps).passed
            with_hold = {**summary(held), "end_still": still, "requested_length": exact, "plan": result.plan.reason}
            _print(prompt, f"{seconds:g} s", "today", without)
            _print(prompt, f"{seconds:g} s", "held", with_hold)
            entry["lengths"].append({"seconds": seconds, "without": without, "with": with_hold})
        results.append(entry)
    elapsed = time.perf_counter() - started
    print(
        f"\nheld rows: plan {results[0]['lengths'][0]['with']['plan'] if lengths else '-'}; "
        f"{elapsed:.0f} s in all on {args.threads} thread(s)"
    )
    report = {"bundle": str(args.bundle), "seeds": args.seeds, "results": results, "seconds": elapsed}
    if args.json:
        from training.infra.files import atomic_write_json

        atomic_write_json(args.json, report)
    return report


def _print(prompt: str, length: str, method: str, row: dict) -> None:
    n = row["n"]
    extra = ""
    if "end_still" in row:
        extra = f"  (tail still {row['end_still']}/{n}, length right {row['requested_length']}/{n})"
    print(
        f"{prompt:42s} {length:>10s}  {method:9s} {row['count_right']:>5d}/{n:<5d} {row['checker']:>4d}/{n:<3d} "
        f"{row['both']:>2d}/{n:<2d} {row['counts']}{extra}",
        flush=True,
    )


if __name__ == "__main__":
    main()
