"""When to say "the model may not know this motion" and "no close match": a bundle's calibrated
thresholds.

    choose_threshold(known, unknown, max_false_alarm=0.10) -> ThresholdChoice   (pure)
    read_calibration(bundle) -> Calibration        (the thresholds, or why there are none)
    write_calibration(bundle_dir, record) -> Path  (atomic: evaluation/calibration.json)
    is_low(score, threshold) -> bool

Two scores are judged, both LaMP cosines of pooled embeddings (`backend.service.engine`, `backend.library`):

* match: a generated motion's pooled motion embedding with its prompt's text embedding (what
  `rank` orders samples by). Below `match_threshold` the model may not know the motion.
* search: a text query's embedding with a library item's pooled embedding. A search whose best
  hit is below `search_threshold` found no close match. Only text queries are calibrated: a search
  by example motion compares two motions, another scale.

Both are chosen by `python -m training calibrate` on data the bundle was not trained on: the
30 out-of-domain prompts (training.eval.out_of_domain) against the held-out test prompts
(training.eval.calibration says how). A score exactly at the threshold is not low.

The record lies in the bundle's evaluation/ folder, which the bundle hash does not cover (the
evaluations are written after the models and rewritten by the pipeline), and names the bundle hash
it was calibrated on: once the bundle is retrained, an old record is ignored, with the reason, until
the bundle is calibrated again (the pipeline's `calibrate` step does it).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from backend.files import atomic_write_json

if TYPE_CHECKING:
    from backend.bundle import Bundle

CALIBRATION_FILE = Path("evaluation") / "calibration.json"
CALIBRATION_FORMAT = 1
DEFAULT_MAX_FALSE_ALARM = 0.10  # a warning on more than 1 in 10 motions the model does know gets ignored
UNKNOWN_WARNING = "the model may not know this motion"
NO_CLOSE_MATCH = "no close match"
CALIBRATE_COMMAND = "python -m training calibrate --bundle {bundle} --data DATA"


@dataclass(frozen=True)
class ThresholdChoice:
    """A threshold and how it splits the two sets: the fraction of each below it (warned)."""

    threshold: float
    unknown_warned: float  # of the scores that should be warned about (out of domain)
    known_warned: float  # of the scores that should not (in domain): false alarms
    unknown_n: int
    known_n: int
    max_false_alarm: float

    def summary(self) -> dict:
        return {
            "threshold": round(self.threshold, 6),
            "out_of_domain": {"n": self.unknown_n, "warned": round(self.unknown_warned, 6)},
            "in_domain": {"n": self.known_n, "warned": round(self.known_warned, 6)},
            "max_false_alarm": self.max_false_alarm,
        }


def _scores(values: Sequence[float], what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError(f"{what}: no scores to calibrate on")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what}: holds NaN or inf")
    return array


def choose_threshold(
    known: Sequence[float],
    unknown: Sequence[float],
    max_false_alarm: float = DEFAULT_MAX_FALSE_ALARM,
    known_groups: Sequence[int] | None = None,
) -> ThresholdChoice:
    """The threshold below which a score is warned about that best separates `unknown` scores
    (should be warned: out-of-domain prompts) from `known` ones (should not): the largest share of
    unknown warned minus known warned (Youden's J), among thresholds that warn at most
    `max_false_alarm` of the known, and of each group of them when `known_groups` labels each known
    score (e.g. by the length it was generated at: no way of generating may warn more). Ties go to
    fewer false alarms, then to the wider gap between scores. The threshold lies halfway between
    two neighbouring scores, so a score the size of one seen in calibration is never on the edge."""
    known, unknown = _scores(known, "known"), _scores(unknown, "unknown")
    if not 0.0 <= max_false_alarm <= 1.0:
        raise ValueError(f"max_false_alarm must be in [0, 1]; got {max_false_alarm}")
    groups = np.zeros(known.size, dtype=np.int64) if known_groups is None else np.asarray(known_groups).reshape(-1)
    if groups.shape != known.shape:
        raise ValueError(f"known_groups: {groups.size} labels for {known.size} known scores")
    values = np.unique(np.concatenate([known, unknown]))
    gaps = np.diff(values)
    # Candidates: below every score (no warning at all), between each pair of neighbours, above all.
    spread = float(values[-1] - values[0]) or 1.0
    candidates = np.concatenate([[values[0] - 0.5 * spread], values[:-1] + gaps / 2, [values[-1] + 0.5 * spread]])
    margins = np.concatenate([[math.inf], gaps / 2, [math.inf]])
    known_sorted, unknown_sorted = np.sort(known), np.sort(unknown)
    known_rate = np.searchsorted(known_sorted, candidates, side="left") / known.size  # share strictly below
    unknown_rate = np.searchsorted(unknown_sorted, candidates, side="left") / unknown.size
    feasible = np.ones(candidates.size, dtype=bool)
    for group in np.unique(groups):
        members = np.sort(known[groups == group])
        feasible &= np.searchsorted(members, candidates, side="left") / members.size <= max_false_alarm + 1e-12
    separation = np.where(feasible, unknown_rate - known_rate, -np.inf)
    # lexicographic: separation (higher), false alarms (lower), margin (wider); the first on equality
    order = np.lexsort((-margins, known_rate, -separation))
    best = int(order[0])
    return ThresholdChoice(
        threshold=float(candidates[best]),
        unknown_warned=float(unknown_rate[best]),
        known_warned=float(known_rate[best]),
        unknown_n=int(unknown.size),
        known_n=int(known.size),
        max_false_alarm=float(max_false_alarm),
    )


def is_low(score: float | None, threshold: float | None) -> bool:
    """Whether `score` is below `threshold` (False when either is unknown)."""
    return score is not None and threshold is not None and float(score) < float(threshold)


@dataclass(frozen=True)
class Calibration:
    """A bundle's thresholds as read from its record; None where there is none, `reason` says why."""

    match_threshold: float | None = None
    search_threshold: float | None = None
    reason: str | None = None  # why there are no thresholds (no record, a stale or damaged one)
    rates: dict | None = None  # the record's rates at the thresholds (for info)

    @property
    def calibrated(self) -> bool:
        return self.match_threshold is not None or self.search_threshold is not None

    def summary(self) -> dict:
        """What /v1/health and `python -m backend info` show."""
        out = {"match_threshold": self.match_threshold, "search_threshold": self.search_threshold}
        if self.reason is not None:
            out["reason"] = self.reason
        if self.rates:
            out["rates"] = self.rates
        return out


def _threshold(section: Any, where: str) -> float | None:
    if section is None:
        return None
    if not isinstance(section, dict):
        raise ValueError(f"{where} must be an object")
    value = section.get("threshold")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}.threshold must be a finite number or null; got {value!r}")
    return float(value)


def _rates(section: Any) -> dict | None:
    if not isinstance(section, dict):
        return None
    return {key: section[key] for key in ("out_of_domain", "in_domain") if key in section}


def read_calibration(bundle: Bundle) -> Calibration:
    """The thresholds of `bundle` (a backend.bundle.Bundle) from evaluation/calibration.json. A
    missing file, a damaged one or one calibrated on another bundle gives no thresholds and the
    reason: the bundle still serves, it only cannot warn."""
    path = Path(bundle.path) / CALIBRATION_FILE
    again = CALIBRATE_COMMAND.format(bundle=bundle.path)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return Calibration(reason=f"not calibrated (no {CALIBRATION_FILE}); run {again}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        return Calibration(reason=f"{path} cannot be read ({error}); run {again}")
    if not isinstance(record, dict) or record.get("format") != CALIBRATION_FORMAT:
        return Calibration(reason=f"{path}: not a calibration record of format {CALIBRATION_FORMAT}; run {again}")
    if record.get("bundle_hash") != bundle.hash:
        return Calibration(
            reason=f"{path} was calibrated on another bundle (hash {str(record.get('bundle_hash'))[:12]}, "
            f"this one is {bundle.hash[:12]}): retrained since; run {again}"
        )
    try:
        match = _threshold(record.get("match"), "match")
        search = _threshold(record.get("search"), "search")
    except ValueError as error:
        return Calibration(reason=f"{path}: {error}; run {again}")
    reasons = [
        f"{name}: {record[name]['reason']}"
        for name, value in (("match", match), ("search", search))
        if value is None and isinstance(record.get(name), dict) and record[name].get("reason")
    ]
    rates = {name: _rates(record.get(name)) for name in ("match", "search") if _rates(record.get(name))}
    return Calibration(
        match_threshold=match, search_threshold=search, reason="; ".join(reasons) or None, rates=rates or None
    )


def write_calibration(bundle_dir: str | os.PathLike, record: dict) -> Path:
    """Write `record` (which must name its bundle_hash) as the bundle's evaluation/calibration.json,
    atomically; returns the path."""
    if not record.get("bundle_hash"):
        raise ValueError("a calibration record must name the bundle_hash it was calibrated on")
    path = Path(bundle_dir) / CALIBRATION_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {"format": CALIBRATION_FORMAT, **record})
    return path
