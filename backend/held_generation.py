"""A generate request with its count held: what the service's /v1/generate, the CLI's `generate`
(and through the service the Blender panel and the batch) make of a prompt and a length.

    held = generate_held(engine, "a person jumps twice", seconds=6.0, seed=0, samples=2)
    held.generation      # backend.generation.Generation: 2 samples of 120 frames, each with its match
    held.plan            # backend.count_hold.HoldPlan (None when no length was asked for)
    held.summary()       # {"held", "reason", "estimated_seconds", "requested_seconds", "segments"}

Asked for a length longer than the length estimator's estimate for a prompt that has a count or an
end ("jumps twice", "sits down"), the model would repeat the action to fill the time; the plan of
`backend.count_hold.plan_count_hold` then makes each sample with `generate_count_hold` (the prompt
at its estimate, then its end state, through `backend.sequence`). Any other request (no length, a
length within the estimate, a prompt that goes on: walking, dancing) is exactly
`Engine.generate(...)`. A bundle without a length estimator has no estimate to hold a count at: its
requests are made as asked (the summary says so).

Held samples are made one after the other with seeds seed, seed + 1, ... as `generate` gives them;
each gets LaMP's match to the prompt as `generate`'s do (the pooled embedding of its whole motion,
the first 196 frames as everywhere), and `rank` orders them best first by it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from backend.count_hold import HoldPlan, generate_count_hold, plan_count_hold
from backend.generation import Generation, MotionSample, frames_from_request

if TYPE_CHECKING:
    from backend.service.engine import Engine

TOKEN_FRAMES = 4  # generated lengths are whole 4-frame tokens


@dataclass(frozen=True)
class HeldGeneration:
    generation: Generation
    plan: HoldPlan | None  # None: no length was asked for, or the bundle has no length estimator
    segments: list[dict]  # [{text, seconds, start, end}] of every sample's frames (one span when not held)
    requested_seconds: float | None = None  # the length asked for, in whole tokens (None: none asked for)
    note: str | None = None  # why no plan was made although a length was asked for

    def summary(self) -> dict | None:
        """What an answer says about the hold: {held, reason, estimated_seconds, requested_seconds,
        segments}; None when no length was asked for (the estimate is the length: nothing to hold)."""
        if self.requested_seconds is None:
            return None
        estimate = None if self.plan is None else round(float(self.plan.estimated_seconds), 4)
        return {
            "held": self.plan is not None and self.plan.held,
            "reason": self.plan.reason if self.plan is not None else self.note,
            "estimated_seconds": estimate,
            "requested_seconds": round(float(self.requested_seconds), 4),
            "segments": self.segments,
        }


def _spans(text: str, frames: int, fps: float) -> list[dict]:
    return [{"text": text.strip(), "seconds": frames / fps, "start": 0, "end": frames}]


def generate_held(
    engine: Engine,
    text: str,
    *,
    seconds: float | None = None,
    frames: int | None = None,
    seed: int = 0,
    guidance: float | None = None,
    iterations: int | None = None,
    samples: int = 1,
    rank: bool = False,
    foot_lock: bool = True,
) -> HeldGeneration:
    """`Engine.generate([text], ...)`'s one Generation, its count held where the plan says so (see
    the module docstring). Errors as `generate` raises them (ValueError naming the field)."""
    fps = float(engine.bundle.fps)
    common = dict(seed=seed, guidance=guidance, iterations=iterations, samples=samples, rank=rank, foot_lock=foot_lock)
    if seconds is None and frames is None:
        return HeldGeneration(engine.generate([text], **common)[0], None, [])
    max_frames = engine.generation_defaults()["max_frames"]
    requested = frames_from_request(seconds, frames, fps, TOKEN_FRAMES, max_frames)
    estimate = engine.estimate_frames([text])  # also checks the text, naming it
    if estimate is None:
        generation = engine.generate([text], frames=requested, **common)[0]
        return HeldGeneration(
            generation,
            None,
            _spans(text, requested, fps),
            requested / fps,
            note="no length estimator in the bundle: made as asked",
        )
    plan = plan_count_hold(text, estimate[0] / fps, requested / fps, fps)
    if not plan.held:
        generation = engine.generate([text], frames=requested, **common)[0]
        return HeldGeneration(generation, plan, _spans(text, requested, fps), requested / fps)
    if int(samples) < 1:
        raise ValueError(f"samples must be >= 1; got {samples}")
    defaults = engine.generation_defaults()
    made, spans = [], None
    for i in range(int(samples)):
        result = generate_count_hold(
            engine,
            text,
            requested / fps,
            seed=int(seed) + i,
            guidance=guidance,
            iterations=iterations,
            foot_lock=foot_lock,
        )
        made.append(
            MotionSample(
                int(seed) + i,
                result.joints,
                np.zeros(0, dtype=np.int64),
                fit=result.fit,
                lock=result.lock,
                skeleton=engine.bundle.skeleton,
            )
        )
        spans = spans or [
            {"text": s["text"], "seconds": float(s["seconds"]), "start": int(s["start"]), "end": int(s["end"])}
            for s in result.segments
        ]
    generation = Generation(
        text=text,
        frames=requested,
        guidance=defaults["guidance"] if guidance is None else float(guidance),
        iterations=defaults["iterations"] if iterations is None else int(iterations),
        samples=_matched(engine, text, made, rank),
        foot_lock=bool(foot_lock),
    )
    return HeldGeneration(generation, plan, spans, requested / fps)


def _matched(engine: Engine, text: str, samples: list[MotionSample], rank: bool) -> list[MotionSample]:
    """Each sample with LaMP's match to `text` (the cosine of the pooled embeddings, as `generate`
    scores its own), best first with `rank` (ties keep seed order)."""
    prompt = engine.embed_text([text])[0]
    scores = engine.embed_motion([sample.features for sample in samples], pooled=True) @ prompt
    order = np.argsort(-scores, kind="stable") if rank else np.arange(len(samples))
    return [replace(samples[i], match=float(scores[i])) for i in order]
