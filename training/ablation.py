"""The paper's ablations on our data, each row trained for the same number of steps and evaluated
the same way.

Table 6, the T2M condition (`run_t2m_ablation`): LaMP-T2M on the same frozen VQ and LaMP runs,
differing only in where the text condition comes from and in the training attention:

    baseline            the frozen pretrained BERT, mean-pooled; bidirectional training
    LaMP text features  the LaMP text transformer's pooled output; bidirectional training
    + query tokens      the LaMP query outputs after they cross-attend to the text; bidirectional
    + causal training   the same, with the decoder-only (causal) training mask: our default

Each bidirectional row also generates bidirectionally (the mode it was trained in); the causal row
generates causally.

Table 5, LaMP's objectives (`run_lamp_ablation`): LaMP trained on the same frozen VQ with the
objectives added one at a time (contrastive; + matching; + motion-grounded text generation; +
text-grounded motion generation = all four), then LaMP-T2M (the shipped design) on each, all
judged by one fixed evaluator (the bundle's LaMP), since each row's own LaMP would grade itself.

Rows train in `work/<key>` and resume there, so an interrupted ablation continues where it stopped;
finished rows are not retrained.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from backend.files import atomic_write_json


@dataclass(frozen=True)
class AblationRow:
    key: str
    name: str
    overrides: dict


_BIDIRECTIONAL = {"model.training_attention": "bidirectional", "model.inference_attention": "bidirectional"}
_CAUSAL = {"model.training_attention": "causal", "model.inference_attention": "causal"}
# The paper's conditions: no caption token states in the prefix, and one precision for every row
# (fp32 on a CPU), whatever the preset ships.
PAPER_CONDITION = {"model.text_tokens": 0, "train.precision": "auto"}
T2M_ROWS: tuple[AblationRow, ...] = (
    AblationRow(
        "bert",
        "baseline (frozen BERT, mean-pooled)",
        {"model.condition_source": "bert", **_BIDIRECTIONAL, **PAPER_CONDITION},
    ),
    AblationRow(
        "lamp_text", "LaMP text features", {"model.condition_source": "lamp_text", **_BIDIRECTIONAL, **PAPER_CONDITION}
    ),
    AblationRow(
        "queries", "+ query tokens", {"model.condition_source": "lamp_queries", **_BIDIRECTIONAL, **PAPER_CONDITION}
    ),
    AblationRow(
        "causal",
        "+ causal training (the paper's model)",
        {"model.condition_source": "lamp_queries", **_CAUSAL, **PAPER_CONDITION},
    ),
    AblationRow(
        "text_tokens",
        "+ caption token states (ours, beyond the paper)",
        {"model.condition_source": "lamp_queries", **_CAUSAL, **PAPER_CONDITION, "model.text_tokens": 32},
    ),
)


# Every row trains its objectives together from the first step (the paper's schedule), so that the
# rows differ in their objectives only; a matching warm-up would also give the rows with matching
# fewer steps of the others at this short budget.
_TOGETHER = {"model.matching_warmup_steps": 0}

LAMP_ROWS: tuple[AblationRow, ...] = (
    AblationRow(
        "contrastive",
        "contrastive only",
        {
            "model.matching_weight": 0.0,
            "model.text_generation_weight": 0.0,
            "model.motion_generation_weight": 0.0,
            **_TOGETHER,
        },
    ),
    AblationRow(
        "matching",
        "+ matching",
        {"model.text_generation_weight": 0.0, "model.motion_generation_weight": 0.0, **_TOGETHER},
    ),
    AblationRow(
        "text_generation", "+ motion-grounded text generation", {"model.motion_generation_weight": 0.0, **_TOGETHER}
    ),
    AblationRow("all", "+ text-grounded motion generation (all four, ours)", dict(_TOGETHER)),
)


@dataclass(frozen=True)
class AblationSettings:
    """What every ablation shares: data, the frozen VQ, where rows train, and how they are evaluated."""

    data_dir: Path
    vq_dir: Path
    work_dir: Path
    preset: str = "small"
    repeats: int = 3
    max_prompts: int | None = 256
    seed: int = 0
    device: str = "auto"
    max_minutes: float | None = None  # stop training by then; the same call later continues


@dataclass(frozen=True, kw_only=True)
class T2MAblationRequest(AblationSettings):
    lamp_dir: Path  # the frozen LaMP run every row conditions on
    steps: int = 1000
    rows: tuple[str, ...] = tuple(row.key for row in T2M_ROWS)
    overrides: dict = field(default_factory=dict)  # preset overrides shared by every row (sizes, batch)


@dataclass(frozen=True, kw_only=True)
class LampAblationRequest(AblationSettings):
    evaluator_dir: Path  # the LaMP run that judges every row (the bundle's)
    lamp_steps: int = 200
    t2m_steps: int = 1000
    rows: tuple[str, ...] = tuple(row.key for row in LAMP_ROWS)
    lamp_overrides: dict = field(default_factory=dict)  # shared by every row (sizes, batch)
    t2m_overrides: dict = field(default_factory=dict)


class _Deadline:
    """Minutes left of an optional budget, for each training call in turn."""

    def __init__(self, minutes: float | None):
        self.end = None if minutes is None else time.monotonic() + 60.0 * minutes

    def left(self) -> float | None:
        return None if self.end is None else max(0.0, (self.end - time.monotonic()) / 60.0)

    def passed(self) -> bool:
        return self.end is not None and time.monotonic() >= self.end


def _finished(run_dir: Path, steps: int) -> bool:
    return (run_dir / "model.safetensors").is_file() and _last_step(run_dir) >= steps


def _last_step(run_dir: Path) -> int:
    from training.infra.run_dir import RunDirectory

    # read_metrics skips a last line cut short by a kill, so the row can be resumed
    return max((record.get("step", 0) for record in RunDirectory(run_dir).read_metrics()), default=0)


def _chosen_rows(table: tuple[AblationRow, ...], keys: tuple[str, ...]) -> list[AblationRow]:
    by_key = {row.key: row for row in table}
    unknown = [key for key in keys if key not in by_key]
    if unknown:
        raise ValueError(f"unknown ablation rows {unknown}; choose from {sorted(by_key)}")
    return [by_key[key] for key in keys]


def _train(run_dir: Path, steps: int, deadline: _Deadline, train: Callable[..., object], say, what: str) -> bool:
    """Train (or resume) `run_dir` to `steps` within the deadline: whether it got there."""
    if _finished(run_dir, steps):
        return True
    if deadline.passed():
        return False
    say(f"training {what} for {steps} steps in {run_dir}")
    train((run_dir / "config.json").is_file(), deadline.left())
    return _finished(run_dir, steps)


def _evaluate(trained, reader, request: AblationSettings, evaluator=None) -> dict:
    """Table 1's figures of a trained T2M run on the test split (the train split for the subset FID)."""
    from training.data import EvalTextMotionDataset
    from training.eval.t2m_metrics import evaluate_t2m

    normalizer = (evaluator or trained.lamp).normalizer
    max_frames = int(trained.config.get("max_frames", 196))
    dataset = EvalTextMotionDataset(reader, "test", seed=0, normalizer=normalizer, max_length=max_frames)
    train_set = EvalTextMotionDataset(reader, "train", seed=0, normalizer=normalizer, max_length=max_frames)
    return dict(
        evaluate_t2m(
            trained,
            dataset,
            train_set,
            repeats=request.repeats,
            max_prompts=request.max_prompts,
            seed=request.seed,
            evaluator=evaluator,
        ).figures
    )


FIGURES_FILE = "ablation_figures.json"


def _figures(run_dir: Path, basis: dict, compute: Callable[[], dict]) -> dict:
    """A row's figures, kept in its run folder: computed again only when the run or what judged it
    (`basis`: steps, evaluator, evaluation settings) changed, so a continued ablation does not
    spend its budget evaluating finished rows again."""
    from backend.files import atomic_write_json

    path = run_dir / FIGURES_FILE
    basis = json.loads(json.dumps(basis))
    if path.is_file():
        stored = json.loads(path.read_text())
        if stored.get("basis") == basis:
            return stored["figures"]
    figures = compute()
    atomic_write_json(path, {"basis": basis, "figures": figures})
    return figures


def _settings(request: AblationSettings, **extra) -> dict:
    return {
        "preset": request.preset,
        "repeats": request.repeats,
        "max_prompts": request.max_prompts,
        "seed": request.seed,
        "data": str(request.data_dir),
        "vq": str(request.vq_dir),
        **extra,
    }


def run_t2m_ablation(request: T2MAblationRequest, progress: Callable[[str], None] | None = None) -> dict:
    """Train (or resume) and evaluate each requested row; returns {complete, settings, rows: [...]}."""
    from training.data import HumanML3DReader
    from training.eval.t2m_metrics import caption_check_rates
    from training.infra import resolve_device
    from training.stages.t2m import T2MRunRequest, load_t2m_run, train_t2m

    say = progress or (lambda message: None)
    if request.steps < 1:
        raise ValueError(f"steps must be at least 1, got {request.steps}")
    chosen = _chosen_rows(T2M_ROWS, request.rows)
    reader = HumanML3DReader(request.data_dir)
    heldout = Path(request.data_dir) / "heldout.json"
    held_ids = json.loads(heldout.read_text()).get("ids", []) if heldout.is_file() else []
    device = resolve_device(request.device)
    deadline = _Deadline(request.max_minutes)
    rows = []
    for row in chosen:
        run_dir = Path(request.work_dir) / row.key

        def train(resume, max_minutes, row=row, run_dir=run_dir):
            train_t2m(
                T2MRunRequest(
                    data_dir=Path(request.data_dir),
                    vq_dir=Path(request.vq_dir),
                    lamp_dir=Path(request.lamp_dir),
                    out_dir=run_dir,
                    preset=request.preset,
                    seed=request.seed,
                    device=request.device,
                    progress=False,
                    overrides={**request.overrides, **row.overrides, "train.total_steps": request.steps},
                    resume=resume,
                    max_minutes=max_minutes,
                )
            )

        if not _train(run_dir, request.steps, deadline, train, say, f"{row.key}: T2M"):
            return _unfinished(rows, row.key)

        def evaluate(run_dir=run_dir):
            trained = load_t2m_run(run_dir, device)
            say(f"{run_dir.name}: evaluating")
            figures = _evaluate(trained, reader, request)
            if held_ids:
                figures["caption_checks"] = caption_check_rates(trained, reader, held_ids, seed=request.seed)
            return figures

        figures = _figures(run_dir, {"steps": _last_step(run_dir), **_settings(request)}, evaluate)
        rows.append(
            {
                "key": row.key,
                "name": row.name,
                "overrides": row.overrides,
                "steps": _last_step(run_dir),
                "run": str(run_dir),
                "figures": figures,
            }
        )
        say(
            f"{row.key}: top-3 {figures.get('generated', {}).get('top3')} FID {figures.get('generated', {}).get('fid')}"
        )
    return {
        "complete": True,
        "rows": rows,
        "settings": _settings(request, steps=request.steps, lamp=str(request.lamp_dir), overrides=request.overrides),
    }


def run_lamp_ablation(request: LampAblationRequest, progress: Callable[[str], None] | None = None) -> dict:
    """Train (or resume) each row's LaMP and T2M, evaluate the T2M with the fixed evaluator."""
    from training.data import HumanML3DReader
    from training.infra import resolve_device
    from training.stages.lamp import LampRunRequest, load_lamp_run, train_lamp
    from training.stages.t2m import T2MRunRequest, load_t2m_run, train_t2m

    say = progress or (lambda message: None)
    if request.lamp_steps < 1 or request.t2m_steps < 1:
        raise ValueError(f"lamp_steps and t2m_steps must be at least 1, got {request.lamp_steps}, {request.t2m_steps}")
    chosen = _chosen_rows(LAMP_ROWS, request.rows)
    device = resolve_device(request.device)
    evaluator = load_lamp_run(request.evaluator_dir, device, vq_dir=str(request.vq_dir))
    reader = HumanML3DReader(request.data_dir)
    deadline = _Deadline(request.max_minutes)
    rows = []
    for row in chosen:
        lamp_dir, t2m_dir = Path(request.work_dir) / row.key / "lamp", Path(request.work_dir) / row.key / "t2m"

        def train_the_lamp(resume, max_minutes, row=row, lamp_dir=lamp_dir):
            train_lamp(
                LampRunRequest(
                    data_dir=Path(request.data_dir),
                    vq_dir=Path(request.vq_dir),
                    out_dir=lamp_dir,
                    preset=request.preset,
                    seed=request.seed,
                    device=request.device,
                    progress=False,
                    overrides={**request.lamp_overrides, **row.overrides, "train.total_steps": request.lamp_steps},
                    resume=resume,
                    max_minutes=max_minutes,
                )
            )

        def train_the_t2m(resume, max_minutes, lamp_dir=lamp_dir, t2m_dir=t2m_dir):
            train_t2m(
                T2MRunRequest(
                    data_dir=Path(request.data_dir),
                    vq_dir=Path(request.vq_dir),
                    lamp_dir=lamp_dir,
                    out_dir=t2m_dir,
                    preset=request.preset,
                    seed=request.seed,
                    device=request.device,
                    progress=False,
                    overrides={**PAPER_CONDITION, **request.t2m_overrides, "train.total_steps": request.t2m_steps},
                    resume=resume,
                    max_minutes=max_minutes,
                )
            )

        if not (
            _train(lamp_dir, request.lamp_steps, deadline, train_the_lamp, say, f"{row.key}: LaMP")
            and _train(t2m_dir, request.t2m_steps, deadline, train_the_t2m, say, f"{row.key}: T2M")
        ):
            return _unfinished(rows, row.key)

        def evaluate(t2m_dir=t2m_dir):
            say(f"{t2m_dir.parent.name}: evaluating")
            return _evaluate(load_t2m_run(t2m_dir, device), reader, request, evaluator)

        basis = {
            "steps": _last_step(t2m_dir),
            "lamp_steps": _last_step(lamp_dir),
            **_settings(request),
            "evaluator": str(evaluator.weights),
        }
        figures = _figures(t2m_dir, basis, evaluate)
        rows.append(
            {
                "key": row.key,
                "name": row.name,
                "overrides": row.overrides,
                "lamp_steps": _last_step(lamp_dir),
                "t2m_steps": _last_step(t2m_dir),
                "run": str(t2m_dir),
                "figures": figures,
            }
        )
        say(
            f"{row.key}: top-1 {figures.get('generated', {}).get('top1')} FID {figures.get('generated', {}).get('fid')}"
        )
    return {
        "complete": True,
        "rows": rows,
        "settings": _settings(
            request, lamp_steps=request.lamp_steps, t2m_steps=request.t2m_steps, evaluator=str(request.evaluator_dir)
        ),
    }


def _unfinished(rows: list[dict], stopped_at: str) -> dict:
    return {"complete": False, "stopped_at": stopped_at, "rows": rows}


def write_ablation(path: str | Path, result: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_json(path, result)
