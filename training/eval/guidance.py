"""Choosing a T2M run's default classifier-free guidance on a validation split (see
training/guidance_choice.py for why and for the file it writes).

Every candidate a is measured by `evaluate_t2m` on the same prompt draws with the same generation
seeds, so the figures differ only by the guidance. The criterion is the lowest FID under the run's
LaMP evaluator: the figure of the paper's Table 1 that compares whole distributions, and one that
exists for any dataset (the caption checkers only read the embedded corpus's captions). A smaller
a whose mean FID lies within the best one's 95% interval ties with it, and ties go to the smaller
a: the less distorting choice, and at a = 0 the cheaper one (one transformer pass per iteration
instead of two, about half the decoding time), which a difference the repeats cannot resolve
should not buy.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Sequence

from training.guidance_choice import GUIDANCE_FILE
from training.infra.files import atomic_write_json, sha256_file

CRITERION = "lowest FID (LaMP evaluator); the smallest a within its 95% interval"


def parse_guidance_values(text: str) -> list[float]:
    """'0,1,2,4' -> [0.0, 1.0, 2.0, 4.0]: finite, >= 0, distinct."""
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"guidance values must be numbers separated by commas; got {text!r}") from None
    if not values:
        raise ValueError("give at least one guidance value")
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise ValueError(f"guidance values must be finite and >= 0; got {text!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"guidance values repeat: {text!r}")
    return values


def choose_guidance(
    trained,
    dataset,
    values: Sequence[float],
    *,
    repeats: int = 3,
    max_prompts: int | None = 256,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Measure each guidance value on `dataset` (an EvalTextMotionDataset of a split the model did
    not train on) and pick one: {guidance, criterion, rows: [{guidance, fid, top3, mm_dist}], ...}.
    Figures are [mean, 95% interval] over the repeats, as in `eval t2m`."""
    from training.eval.t2m_metrics import evaluate_t2m  # torch: not needed to render a stored choice

    say = progress or (lambda message: None)
    rows, prompts = [], None
    for value in values:
        report = evaluate_t2m(
            trained, dataset, repeats=repeats, max_prompts=max_prompts, guidance=float(value), mm_texts=0, seed=seed
        )
        generated = report.figures["generated"]
        rows.append({"guidance": float(value), **{name: generated.get(name) for name in ("fid", "top3", "mm_dist")}})
        prompts = report.prompts
        say(f"guidance {value:g}: FID {generated['fid'][0]:.4f}")
    return {
        "guidance": pick_guidance(rows),
        "criterion": CRITERION,
        "rows": rows,
        "repeats": repeats,
        "prompts": prompts,
        "seed": seed,
    }


def pick_guidance(rows: Sequence[dict]) -> float:
    """CRITERION over rows [{guidance, fid: [mean, 95% half-width]}]: the smallest guidance whose mean
    FID is at most the lowest mean plus that row's half-width."""
    if not rows:
        raise ValueError("no guidance values were measured")
    best = min(rows, key=lambda row: (row["fid"][0], row["guidance"]))
    bound = best["fid"][0] + best["fid"][1]
    return min(row["guidance"] for row in rows if row["fid"][0] <= bound)


def write_guidance_choice(run_dir: str | os.PathLike, weights: str | os.PathLike, split: str, choice: dict) -> dict:
    """The choice into the run's guidance.json (atomically), tied to the weights it was measured on;
    returns the record written."""
    record = {**choice, "split": split, "weights": str(weights), "weights_sha256": sha256_file(Path(weights))}
    atomic_write_json(Path(run_dir) / GUIDANCE_FILE, record)
    return record


def guidance_table(choice: dict) -> list[str]:
    """Markdown lines: what was measured, then each candidate with the chosen one marked (the
    results report prints the same lines)."""

    def cell(figure) -> str:
        return "–" if figure is None else f"{figure[0]:.3f} ± {figure[1]:.3f}"

    lines = [
        f"Eq. 4's a measured on {choice.get('repeats', '?')} draws of {choice.get('prompts', '?')} "
        f"{choice.get('split', 'val')} prompts, the same prompts and seeds for every value; criterion: "
        f"{choice.get('criterion', '?')}.",
        "",
        "| guidance a | FID | top-3 | MM-Dist |",
        "|---|---|---|---|",
    ]
    for row in choice.get("rows", []):
        mark = " (chosen)" if row.get("guidance") == choice.get("guidance") else ""
        lines.append(
            f"| {row.get('guidance', '?'):g}{mark} | {cell(row.get('fid'))} | {cell(row.get('top3'))} | "
            f"{cell(row.get('mm_dist'))} |"
        )
    return lines
