"""The service's sequence endpoints (`backend.sequence` over HTTP), registered by `create_app`:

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
import secrets
import threading
from collections import OrderedDict
from typing import Annotated, Literal, Optional

from fastapi import HTTPException
from fastapi import Path as PathParam
from fastapi.responses import Response
from pydantic import BaseModel, BeforeValidator, Field, StrictBool, ValidationError, field_validator
from starlette.concurrency import run_in_threadpool

from backend.sequence import MAX_SEGMENTS, MAX_TOTAL_SECONDS
from backend.server import (
    GENERATION_RESPONSES,
    JOINTS_FORMATS,
    MAX_GUIDANCE,
    MAX_ITERATIONS,
    MAX_SEED,
    MAX_TEXT_CHARS,
    TEXT_SCHEMA,
    GeneratedSample,
    _body,
    _bounded,
    _check_text,
    _documented_body,
    _generation_errors,
    _problem,
    _sample_json,
)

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
    def _text(cls, value):
        return _check_text(value)


def _checked_segments(value):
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
    guidance: Optional[float] = Field(
        None,
        ge=0,
        le=MAX_GUIDANCE,
        allow_inf_nan=False,
        strict=True,
        description="eq. 4's alpha (0 = purely conditional); default from the bundle",
    )
    iterations: Optional[_bounded(ge=1, le=MAX_ITERATIONS)] = Field(
        None, description="decoding iterations; default from the bundle"
    )
    foot_lock: StrictBool = Field(
        True,
        description="pin planted feet where they landed, once over the whole "
        "sequence (a contact may span a seam); fitted onto the bundle's "
        "skeleton either way",
    )
    joints_format: Literal["list", "base64"] = Field("list", description="as for /v1/generate")

    @field_validator("segments")
    @classmethod
    def _total(cls, value):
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


def _made(engine, request: SequenceRequest, progress=None, cancelled=None):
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


def sequence_json(result, seed: int, guidance: float, iterations: int, foot_lock: bool, joints_format: str) -> str:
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


class SequenceJob:
    """A sequence being made on its own thread (POST /v1/sequence/jobs)."""

    def __init__(self, request: SequenceRequest):
        self.id = secrets.token_hex(16)
        self.request = request
        self.status, self.done, self.total = "running", 0, len(request.segments)
        self.error: str | None = None
        self.result = None  # (SequenceResult, guidance, iterations) once done
        self.cancel = threading.Event()
        self.thread: threading.Thread | None = None

    def run(self, engine) -> None:
        from backend.sequence import SequenceCancelled

        def progress(done: int, total: int) -> None:
            self.done = done

        try:
            self.result = _made(engine, self.request, progress, self.cancel.is_set)
            self.status = "cancelled" if self.cancel.is_set() else "done"
        except SequenceCancelled:
            self.status = "cancelled"
        except HTTPException as error:
            self.error, self.status = str(error.detail), "failed"
        except Exception as error:  # noqa: BLE001 - reported through the job: the service stays up
            message = error.errors()[0]["msg"] if hasattr(error, "errors") else f"{type(error).__name__}: {error}"
            self.error, self.status = message, "failed"
        if self.status == "cancelled":
            self.result = None  # nothing of a cancelled sequence is kept

    def state_json(self) -> str:
        head = json.dumps(
            {"id": self.id, "status": self.status, "done": self.done, "total": self.total, "error": self.error}
        )
        if self.status != "done" or self.result is None:
            return head
        result, guidance, iterations = self.result
        request = self.request
        body = sequence_json(result, request.seed, guidance, iterations, request.foot_lock, request.joints_format)
        return head[:-1] + f',"result":{body}}}'


class SequenceJobs:
    """The service's sequence jobs: at most MAX_RUNNING_SEQUENCES running, the most recent
    MAX_KEPT_SEQUENCE_JOBS finished ones kept."""

    def __init__(self):
        self._jobs: OrderedDict[str, SequenceJob] = OrderedDict()
        self._lock = threading.Lock()

    def start(self, engine, request: SequenceRequest) -> SequenceJob:
        with self._lock:
            running = [job for job in self._jobs.values() if job.status == "running"]
            if len(running) >= MAX_RUNNING_SEQUENCES:
                raise HTTPException(
                    409,
                    detail=f"sequence: {len(running)} sequences are being made already (at most "
                    f"{MAX_RUNNING_SEQUENCES}); wait for one or cancel it "
                    "(DELETE /v1/sequence/jobs/{id})",
                )
            job = SequenceJob(request)
            self._jobs[job.id] = job
            finished = [key for key, old in self._jobs.items() if old.status != "running"]
            for key in finished[: max(0, len(self._jobs) - MAX_KEPT_SEQUENCE_JOBS)]:
                del self._jobs[key]
        job.thread = threading.Thread(target=job.run, args=(engine,), name=f"sequence-{job.id[:8]}", daemon=True)
        job.thread.start()
        return job

    def get(self, job_id: str) -> SequenceJob:
        job = self._jobs.get(job_id)
        if job is None:
            raise HTTPException(
                404,
                detail=f"sequence: no job {job_id!r} (the most recent {MAX_KEPT_SEQUENCE_JOBS} finished ones are kept)",
            )
        return job


def add_sequence_routes(app, state, guarded) -> None:
    """The sequence endpoints on `app` (create_app's), answered from `state`'s engine."""
    from backend.engine import StageMissingError

    jobs = SequenceJobs()
    state.sequence_jobs = jobs  # (for tests and shutdown to see)

    def ready():
        engine = state.ready_engine()
        try:
            engine.generation_defaults()
        except StageMissingError as error:
            raise HTTPException(409, detail=f"t2m: {error}") from None
        return engine

    @app.post(
        "/v1/sequence",
        response_model=SequenceResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(SequenceRequest),
        responses=GENERATION_RESPONSES,
    )
    def sequence(request: SequenceRequest = _body(SequenceRequest)):
        """One continuous motion of the segments in order: each later segment in-painted after the motion so
        far, seams blended, the skeleton fit and the foot lock once over the whole. For progress and cancel,
        POST /v1/sequence/jobs instead."""
        engine = ready()
        result, guidance, iterations = _made(engine, request)
        return Response(
            content=sequence_json(result, request.seed, guidance, iterations, request.foot_lock, request.joints_format),
            media_type="application/json",
        )

    @app.post(
        "/v1/sequence/jobs",
        status_code=202,
        response_model=SequenceJobState,
        dependencies=guarded,
        openapi_extra=_documented_body(SequenceRequest),
        responses={
            **GENERATION_RESPONSES,
            409: _problem(f"no usable t2m stage, or {MAX_RUNNING_SEQUENCES} sequences are being made already"),
        },
    )
    async def start_sequence(request: SequenceRequest = _body(SequenceRequest)):
        """Make a sequence in the background (the body of POST /v1/sequence): poll GET for its progress
        and, once done, its result; DELETE cancels it."""
        engine = await run_in_threadpool(ready)
        job = await run_in_threadpool(jobs.start, engine, request)
        return Response(content=job.state_json(), status_code=202, media_type="application/json")

    @app.get("/v1/sequence/jobs/{job_id}", response_model=SequenceJobState, dependencies=guarded, responses=UNKNOWN_JOB)
    def sequence_state(job_id: JOB_ID_PARAM):
        return Response(content=jobs.get(job_id).state_json(), media_type="application/json")

    @app.delete(
        "/v1/sequence/jobs/{job_id}", response_model=SequenceJobState, dependencies=guarded, responses=UNKNOWN_JOB
    )
    async def cancel_sequence(job_id: JOB_ID_PARAM):
        """Cancel a sequence: it stops before its next segment (the one in flight is finished first) and
        keeps nothing; a finished job stays as it was."""
        job = jobs.get(job_id)
        job.cancel.set()
        if job.thread is not None:
            await run_in_threadpool(job.thread.join, CANCEL_WAIT_SECONDS)
        return Response(content=job.state_json(), media_type="application/json")
