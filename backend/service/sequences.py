"""The service's sequences (`backend.sequence` over HTTP): their bodies, answers and jobs; the routes
are backend.service.routes.sequence's:

    POST   /v1/sequence             {segments: [{text, seconds}], seed, guidance, iterations, foot_lock,
                                     joints_format} -> the generate answer's format for the one motion,
                                     with "segments": [{text, seconds, start, end}] (its frames)
    POST   /v1/sequence/jobs        the same body -> 202 {id, status, done, total}: made in the background
    GET    /v1/sequence/jobs/{id}   progress (segments done of total); with status "done" also "result",
                                     the answer POST /v1/sequence gives
    DELETE /v1/sequence/jobs/{id}   cancel: it stops before its next segment and keeps nothing

Validation follows the other endpoints (422 naming the field; a bad segment is named by its index,
the first bad one), a bundle without a usable t2m stage is a 409 on both POSTs, and at most
MAX_RUNNING_SEQUENCES jobs run at once (409 beyond: each holds a worker thread for minutes on a CPU).
Finished jobs are kept, the most recent MAX_KEPT_SEQUENCE_JOBS of them, for their results to be read.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Any, Literal, Optional

from fastapi import Path as PathParam
from pydantic import BaseModel, BeforeValidator, Field, StrictBool, ValidationError, field_validator

from backend.sequence import MAX_SEGMENTS, MAX_TOTAL_SECONDS
from backend.service.answers import _sample_json
from backend.service.errors import _generation_errors, _problem
from backend.service.fields import (
    TEXT_SCHEMA,
    GuidanceOption,
    IterationsOption,
    JointsFormatOption,
    _bounded,
    _check_text,
)
from backend.service.jobs import JobRegistry, ProgressJob
from backend.service.limits import JOINTS_FORMATS, MAX_SEED, MAX_TEXT_CHARS
from backend.service.schemas import GeneratedSample

if TYPE_CHECKING:
    from collections.abc import Callable

    from backend.sequence import SequenceResult
    from backend.service.engine import Engine

MIN_SEGMENT_SECONDS = 0.4  # two 4-frame tokens at 20 fps: the shortest segment backend.sequence takes
MAX_RUNNING_SEQUENCES = 2
MAX_KEPT_SEQUENCE_JOBS = 16
JOB_ID = r"^[0-9a-f]{32}$"
CANCEL_WAIT_SECONDS = 30  # a segment in flight is finished first (a forward pass cannot be interrupted)


class SequenceSegment(BaseModel):
    model_config = {"extra": "forbid"}

    text: str = Field(
        ...,
        description=f"the segment's prompt, 1 to {MAX_TEXT_CHARS} characters (not only spaces, no "
        "control characters but tabs and line breaks)",
        json_schema_extra=TEXT_SCHEMA,
    )
    seconds: float = Field(
        ...,
        ge=MIN_SEGMENT_SECONDS,
        le=MAX_TOTAL_SECONDS,
        allow_inf_nan=False,
        strict=True,
        description=f"its length, {MIN_SEGMENT_SECONDS:g} to {MAX_TOTAL_SECONDS:g} s (longer than "
        "one clip's 9.8 s is fine: it is made of several); the segments' boundaries "
        "fall on the frames nearest their summed seconds",
    )

    @field_validator("text")
    @classmethod
    def _text(cls, value: str):
        return _check_text(value)


def _checked_segments(value: Any):
    """Each segment validated in turn, the first bad one named by its index (a field's check stops
    at its first bad value, as everywhere in this service); the count checked first."""
    if not isinstance(value, list):
        return value  # the list type's own error
    if len(value) > MAX_SEGMENTS:
        raise ValueError(f"{len(value)} segments; a sequence has at most {MAX_SEGMENTS}")
    checked = []
    for index, item in enumerate(value):
        try:
            checked.append(item if isinstance(item, SequenceSegment) else SequenceSegment.model_validate(item))
        except ValidationError as error:
            first = error.errors()[0]
            field = ".".join(str(part) for part in first.get("loc", ()))
            message = str(first.get("msg", "invalid")).removeprefix("Value error, ")
            raise ValueError(f"segment {index}{' ' + field if field else ''}: {message}") from None
    return checked


class SequenceRequest(BaseModel):
    model_config = {"extra": "forbid"}

    segments: Annotated[list[SequenceSegment], BeforeValidator(_checked_segments)] = Field(
        ...,
        min_length=1,
        max_length=MAX_SEGMENTS,
        description=f"the prompts in order with their seconds: 1 to {MAX_SEGMENTS} segments, "
        f"{MAX_TOTAL_SECONDS:g} s in all at most",
    )
    seed: _bounded(ge=0, le=MAX_SEED) = Field(0, description="segment i's clips use seeds from seed + 1000 i")
    guidance: GuidanceOption = None
    iterations: IterationsOption = None
    foot_lock: StrictBool = Field(
        True,
        description="pin planted feet where they landed, once over the whole "
        "sequence (a contact may span a seam); fitted onto the bundle's "
        "skeleton either way",
    )
    joints_format: JointsFormatOption = "list"

    @field_validator("segments")
    @classmethod
    def _total(cls, value: list[SequenceSegment]):
        total = sum(segment.seconds for segment in value)
        if total > MAX_TOTAL_SECONDS:
            raise ValueError(f"{total:g} s in all; a sequence lasts at most {MAX_TOTAL_SECONDS:g} s")
        return value


class SequenceSpan(BaseModel):
    text: str
    seconds: float = Field(..., description="as asked")
    start: int = Field(..., description="the segment's first frame in the motion")
    end: int = Field(..., description="one past its last frame: end - start is its seconds at the fps, to a frame")


class SequenceResponse(BaseModel):
    fps: float
    frames: int
    guidance: float
    iterations: int
    foot_lock: bool
    joints_format: Literal["list", "base64"] = "list"
    segments: list[SequenceSpan]
    samples: list[GeneratedSample] = Field(..., description="one: the whole sequence (seed: the request's)")


class SequenceJobState(BaseModel):
    id: str
    status: Literal["running", "done", "failed", "cancelled"]
    done: int = Field(..., description="segments made")
    total: int = Field(..., description="segments asked for")
    error: Optional[str] = None
    result: Optional[SequenceResponse] = Field(
        None, description='with status "done": the sequence, as POST /v1/sequence answers it'
    )


BODY_MODELS = (SequenceRequest,)
JOB_ID_PARAM = Annotated[str, PathParam(pattern=JOB_ID, description="a sequence job's id")]
UNKNOWN_JOB = {
    404: _problem(
        f"no such sequence job (or it was dropped: the most recent {MAX_KEPT_SEQUENCE_JOBS} finished ones are kept)"
    )
}


def _made(
    engine: Engine,
    request: SequenceRequest,
    progress: Callable[[int, int], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
):
    """(SequenceResult, guidance, iterations); 409 without a usable t2m stage, 422 for what the
    models cannot make."""
    from backend.sequence import generate_sequence

    with _generation_errors("segments"):
        defaults = engine.generation_defaults()
        result = generate_sequence(
            engine,
            [(s.text, s.seconds) for s in request.segments],
            seed=request.seed,
            guidance=request.guidance,
            iterations=request.iterations,
            foot_lock=request.foot_lock,
            progress=progress,
            cancelled=cancelled,
        )
    guidance = defaults["guidance"] if request.guidance is None else float(request.guidance)
    iterations = defaults["iterations"] if request.iterations is None else int(request.iterations)
    return result, guidance, iterations


def sequence_json(
    result: SequenceResult, seed: int, guidance: float, iterations: int, foot_lock: bool, joints_format: str
) -> str:
    """The answer's JSON text: the generate answer's head and one sample (written directly, as
    /v1/generate's: thousands of frames the generic way would cost more than making them)."""
    from types import SimpleNamespace

    if joints_format not in JOINTS_FORMATS:
        raise ValueError(f"joints_format must be one of {JOINTS_FORMATS}; got {joints_format!r}")
    head = json.dumps(
        {
            "fps": result.fps,
            "frames": int(len(result.joints)),
            "guidance": guidance,
            "iterations": iterations,
            "foot_lock": foot_lock,
            "joints_format": joints_format,
            "segments": [
                {"text": s["text"], "seconds": s["seconds"], "start": int(s["start"]), "end": int(s["end"])}
                for s in result.segments
            ],
        }
    )
    sample = SimpleNamespace(seed=seed, joints=result.joints, fit=result.fit, match=None)
    return head[:-1] + f',"samples":[{_sample_json(sample, joints_format)}]}}'


class SequenceJob(ProgressJob):
    """A sequence being made on its own thread (POST /v1/sequence/jobs): `done` counts its segments."""

    def __init__(self, key: str, request: SequenceRequest):
        super().__init__(key, total=len(request.segments))
        self.request = request  # the result: (SequenceResult, guidance, iterations) once done

    def make(self, engine: Engine) -> None:
        from backend.sequence import SequenceCancelled

        def progress(done: int, total: int) -> None:
            self.done = done

        def work():
            made = _made(engine, self.request, progress, self.cancel.is_set)
            if self.cancel.is_set():  # finished meanwhile: nothing of a cancelled sequence is kept
                raise SequenceCancelled()
            return made

        self.run(work, cancelled=(SequenceCancelled,))

    def result_json(self) -> str:
        result, guidance, iterations = self.result
        request = self.request
        return sequence_json(result, request.seed, guidance, iterations, request.foot_lock, request.joints_format)


def sequence_jobs() -> JobRegistry[SequenceJob]:
    """The service's sequence jobs: at most MAX_RUNNING_SEQUENCES running, the most recent
    MAX_KEPT_SEQUENCE_JOBS finished ones kept."""
    return JobRegistry(
        unknown=lambda job_id: (
            f"sequence: no job {job_id!r} (the most recent {MAX_KEPT_SEQUENCE_JOBS} finished ones are kept)"
        ),
        max_running=MAX_RUNNING_SEQUENCES,
        busy=lambda running: (
            f"sequence: {running} sequences are being made already (at most "
            f"{MAX_RUNNING_SEQUENCES}); wait for one or cancel it (DELETE /v1/sequence/jobs/{{id}})"
        ),
        max_kept=MAX_KEPT_SEQUENCE_JOBS,
    )
