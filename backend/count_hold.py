"""Counts that hold whatever the length: a counted or ending prompt is made at its own length, then
continued in its end state to the length asked for.

    result = generate_count_hold(engine, "a person jumps twice", seconds=6.0, seed=0)
    result.joints   # (120, 22, 3): two jumps (2.6 s, the length estimator's), then 3.4 s standing
    result.plan     # HoldPlan: the segments made, and why

Asked for a length, the model fills it by repeating what it was asked: "a person jumps twice" at its
estimated 2.6 s jumps twice, at 6 s five or six times (10 of 10 seeds wrong; benchmarks/counts_eval.py).
So when a prompt has a count ("twice", "three times", "four steps"), an end ("... and stops") or is one
bounded action ("sits down", "kicks"), and the request is longer than the length estimator's estimate
for it, the prompt is generated at the estimate and the rest of the time is a second segment of the
prompt's end state, in-painted after it through `backend.sequence` (the root, facing and pose carried
on, the seam blended, fitted and foot-locked once): standing still, sitting or lying still after an
action that ends there, or the last activity when it is continuous ("... then walks forward").
A prompt without a count or an end (walking, dancing, waving) fills the time as before.

`plan_count_hold` is the decision alone (pure: prompt, estimate, request -> segments);
`prompt_end` the reading of the prompt it rests on; `generate_count_hold` makes the motion.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from backend.prompt_counts import has_count, split_clauses
from backend.sequence import MAX_TOTAL_SECONDS, Segment, generate_sequence
from backend.text_checks import check_text

if TYPE_CHECKING:
    from backend.service.engine import Engine

STANDING = "a person stands still"
SITTING = "a person sits still"
LYING = "a person lies still on the ground"
# A clause that is an end: the body stops, or holds still.
_END = re.compile(
    r"\b(?:stops?|stopping|stopped|halts?|halting|freezes|comes? to (?:a )?(?:stop|halt|rest)|"
    r"(?:stands?|stays?|remains?|holds?|waits?|is standing|standing) still|stands? there|rests?)\b",
    re.IGNORECASE,
)
# Activities that go on for as long as they are given (no end of their own).
_CONTINUOUS = re.compile(
    r"\b(?:walk|jog|run|sprint|march|stroll|pace|wander|shuffle|stagger|limp|skip|dance|"
    r"sway|swim|wave|clap|idle|stand|breathe|shake|spin|circle|hop around|jump around|"
    r"jump up and down|bounce|exercise|stretch)(?:s|es|ing|ed)?\b",
    re.IGNORECASE,
)
# One bounded action: it is done once, and then the body is in its end state.
_SINGLE = re.compile(
    r"\b(?:sit|sits|sat|sitting) down|\b(?:stand|stands|stood|get|gets|got) up|"
    r"\b(?:lie|lies|lay|lays|lying) down|\b(?:jump|jumps|jumped|kick|kicks|kicked|punch|punches|"
    r"punched|bow|bows|bowed|squat|squats|squatted|kneel|kneels|knelt|crouch|crouches|crouched|"
    r"throw|throws|threw|fall|falls|fell|turn|turns|turned|pick|picks|picked|reach|reaches|"
    r"reached|lift|lifts|lifted|climb|climbs|climbed|trip|trips|tripped|leap|leaps|leaped)\b",
    re.IGNORECASE,
)
# Words that make an action go on ("jumps repeatedly", "keeps kicking", "jumps around").
_REPEATED = re.compile(
    r"\b(?:repeatedly|keeps?|keeping|continu\w*|over and over|again and again|back and forth|"
    r"in circles|several|many|multiple|a few|some|(?:jump|jumps|jumping|hop|hops|hopping) "
    r"(?:around|about|up and down))\b",
    re.IGNORECASE,
)
_SITS = re.compile(
    r"\b(?:sit|sits|sat|sitting) down\b|\bon (?:a|the) (?:chair|floor|ground|bench|stool)\b|"
    r"\bkneel|\bknelt\b",
    re.IGNORECASE,
)
_LIES = re.compile(r"\b(?:lie|lies|lay|lays|lying) down\b|\bfalls? (?:down|over)\b|\bfell\b", re.IGNORECASE)
_RISES = re.compile(r"\b(?:stand|stands|stood|get|gets|got) up\b", re.IGNORECASE)
_SUBJECT = re.compile(
    r"^(?:a|an|the|this|that|someone|somebody|person|man|woman|human|figure|character|he|she|"
    r"they|it)\b",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class PromptEnd:
    bounded: bool  # the prompt has a count, an end or one bounded action: it ends before a long request does
    reason: str  # "count", "end", "single action" or "continuous" (what decided it)
    end_text: str | None  # what the body does after it (None when not bounded)


@dataclass(frozen=True)
class HoldPlan:
    segments: tuple[Segment, ...]  # what to generate, in order (one: the prompt as asked)
    held: bool  # whether the prompt was made at its own length and continued in its end state
    reason: str  # why, in words
    estimated_seconds: float
    requested_seconds: float


@dataclass(frozen=True)
class CountHoldResult:
    joints: np.ndarray  # (T, 22, 3) float32, fitted and (with foot_lock) locked
    fps: float
    plan: HoldPlan
    segments: list[dict]  # per segment: text, start and end frame of its part of `joints`, seconds
    fit: dict | None
    lock: dict | None


def _with_subject(clause: str) -> str:
    """A clause as a prompt of its own: "walks forward" -> "a person walks forward"."""
    clause = clause.strip().rstrip(".")
    if re.match(r"^(?:he|she|they|it)\b", clause, re.IGNORECASE):
        return "a person" + clause[clause.index(" ") :] if " " in clause else "a person"
    if _SUBJECT.match(clause):
        return clause
    if re.match(r"^\w+ing\b", clause):
        return f"a person is {clause}"
    return f"a person {clause}"


def _is_single(clause: str) -> bool:
    return bool(_SINGLE.search(clause)) and not _REPEATED.search(clause)


def _is_continuous(clause: str) -> bool:
    return (
        bool(_CONTINUOUS.search(clause))
        and not _is_single(clause)
        and not has_count(clause)
        and not _END.search(clause)
    )


def _resting_end(prompt: str) -> str:
    """The still pose the prompt ends in: sitting or lying when its last change of posture goes
    there, else standing."""
    last_sit = max((m.end() for m in _SITS.finditer(prompt)), default=-1)
    last_lie = max((m.end() for m in _LIES.finditer(prompt)), default=-1)
    last_rise = max((m.end() for m in _RISES.finditer(prompt)), default=-1)
    if max(last_sit, last_lie) > last_rise:
        return SITTING if last_sit > last_lie else LYING
    return STANDING


def prompt_end(prompt: str) -> PromptEnd:
    """Whether the prompt ends (and in what state) or goes on for as long as it is given.

    Bounded: it has a count (`backend.prompt_counts.has_count`), a clause after the first that is an
    end ("... and stops", "... then stands still"), or a bounded action ("sits down", "jumps", "kicks",
    "turns around", ...) not made to go on ("repeatedly", "keeps", "several", "jumps around"). Its
    end state: the last clause when that is a continuous activity without a count ("..., then walks
    forward" -> "a person walks forward"), else sitting or lying still when the prompt's last change
    of posture goes there, else standing still. Anything else (walking, dancing, waving, clapping
    without a count) is continuous."""
    check_text(prompt, "prompt")
    clauses = split_clauses(prompt) or [prompt.strip()]
    if has_count(prompt):
        reason = "count"
    elif any(_END.search(clause) for clause in clauses[1:]):  # alone ("stands still") it is an activity
        reason = "end"
    elif any(_is_single(clause) for clause in clauses):
        reason = "single action"
    else:
        return PromptEnd(False, "continuous", None)
    last = clauses[-1]
    end_text = _with_subject(last) if _is_continuous(last) else _resting_end(prompt)
    return PromptEnd(True, reason, end_text)


def _frames(seconds: float, fps: float, unit: int = 4) -> int:
    return max(unit, unit * int(math.floor(seconds * fps / unit + 0.5)))


def plan_count_hold(
    prompt: str, estimated_seconds: float, requested_seconds: float, fps: float = 20.0, min_rest_seconds: float = 0.4
) -> HoldPlan:
    """What to generate for `prompt` asked for `requested_seconds`, the length estimator having
    estimated `estimated_seconds` for it: the prompt as asked (one segment) when it is continuous
    or the request is not longer than the estimate by at least `min_rest_seconds` (the shortest
    segment a sequence makes); else the prompt at its estimate, then its end state to the request.
    Lengths are whole 4-frame tokens, the two segments summing to the request's frames."""
    for name, value in (("estimated_seconds", estimated_seconds), ("requested_seconds", requested_seconds)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
    if requested_seconds > MAX_TOTAL_SECONDS:
        raise ValueError(
            f"requested_seconds: {requested_seconds:g} s is more than the {MAX_TOTAL_SECONDS:g} s a motion may last"
        )
    total, first = _frames(requested_seconds, fps), _frames(estimated_seconds, fps)
    end = prompt_end(prompt)
    as_asked = (Segment(prompt.strip(), total / fps),)
    if not end.bounded:
        return HoldPlan(
            as_asked, False, "no count or end: the prompt fills the time", estimated_seconds, requested_seconds
        )
    if (total - first) / fps < max(min_rest_seconds, 8 / fps):
        return HoldPlan(
            as_asked,
            False,
            f"{end.reason}: the request fits the estimate ({first / fps:g} s)",
            estimated_seconds,
            requested_seconds,
        )
    segments = (Segment(prompt.strip(), first / fps), Segment(end.end_text, (total - first) / fps))
    return HoldPlan(
        segments,
        True,
        f"{end.reason}: {first / fps:g} s as estimated, then {end.end_text!r}",
        estimated_seconds,
        requested_seconds,
    )


def estimated_seconds(engine: Engine, prompt: str) -> float:
    """The length estimator's most probable length for the prompt, in seconds (what `generate`
    makes when given no length). ValueError when the bundle has no length estimator: there is no
    estimate to hold a count at."""
    check_text(prompt, "prompt")
    frames = engine.estimate_frames([prompt])
    if frames is None:
        raise ValueError("no length estimator in the bundle: a count cannot be held at the prompt's own length")
    return frames[0] / float(engine.bundle.fps)


def generate_count_hold(
    engine: Engine,
    prompt: str,
    seconds: float,
    *,
    seed: int = 0,
    guidance: float | None = None,
    iterations: int | None = None,
    foot_lock: bool = True,
    progress: Callable[[int, int], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> CountHoldResult:
    """`prompt` made `seconds` long with its count held (see the module docstring): the plan of
    `plan_count_hold` on the engine's estimate. A one-segment plan of at most one clip is exactly
    `engine.generate(prompt, seconds=...)`; longer ones go through `backend.sequence.generate_sequence`
    (seeds as it gives them; `progress(done, total)` per segment, `cancelled()` before each, raising
    SequenceCancelled)."""
    check_text(prompt, "prompt")
    fps = float(engine.bundle.fps)
    plan = plan_count_hold(prompt, estimated_seconds(engine, prompt), seconds, fps)
    frames = _frames(seconds, fps)
    if len(plan.segments) == 1 and frames <= engine.generation_defaults()["max_frames"]:
        from backend.sequence import SequenceCancelled

        if cancelled is not None and cancelled():
            raise SequenceCancelled("stopped before segment 0")
        sample = engine.generate(
            [prompt], frames=frames, seed=seed, guidance=guidance, iterations=iterations, foot_lock=foot_lock
        )[0].samples[0]
        if progress is not None:
            progress(1, 1)
        spans = [{"text": prompt.strip(), "start": 0, "end": len(sample.joints), "seconds": frames / fps}]
        return CountHoldResult(sample.joints, fps, plan, spans, sample.fit, sample.lock)
    result = generate_sequence(
        engine,
        plan.segments,
        seed=seed,
        guidance=guidance,
        iterations=iterations,
        foot_lock=foot_lock,
        progress=progress,
        cancelled=cancelled,
    )
    return CountHoldResult(result.joints, result.fps, plan, result.segments, result.fit, result.lock)
