"""The service's paths (`backend.follow_path` over HTTP): their bodies, answers and jobs; the routes
are backend.service.routes.path's:

    POST   /v1/path             {text, points: [[x, z] | [x, y, z], ...], seed, guidance, iterations,
                                 foot_lock, joints_format} -> the generate answer's format for the one
                                 motion, with path_length (m), speed (m/s), seconds (of locomotion
                                 generated) and reached_end
    POST   /v1/path/jobs        the same body -> 202 {id, status, done, total}: made in the background
    GET    /v1/path/jobs/{id}   progress (steps done of total: the speed probe, then each segment); with
                                 status "done" also "result", the answer POST /v1/path gives
    DELETE /v1/path/jobs/{id}   cancel: it stops before its next step and keeps nothing

The points are a polyline on the ground in the joints' frame (Y up, metres): [x, z] pairs, or
[x, y, z] points whose y is ignored; every point as wide as the first, at least 2 distinct ones and
at most MAX_PATH_POINTS, at most MAX_PATH_METRES long. The character starts at the first point facing
along the path. How much motion a path needs depends on the prompt's speed, measured on a probe clip
once the request is valid: a path that needs more than the 300 s a motion may last (a sequence's
limit) is a 422 on points, a prompt that does not travel (slower than 0.2 m/s) a 422 on text.
A bundle without a usable t2m stage is a 409, and at most MAX_RUNNING_PATHS jobs run at once (409
beyond). Finished jobs are kept, the most recent MAX_KEPT_PATH_JOBS of them, for their results.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from typing import TYPE_CHECKING, Annotated, Any, Literal, Optional

from fastapi import HTTPException
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, Field, PlainValidator, StrictBool, WithJsonSchema, field_validator

from backend.service.answers import _sample_json
from backend.service.errors import _problem
from backend.service.fields import (
    TEXT_SCHEMA,
    GuidanceOption,
    IterationsOption,
    JointsFormatOption,
    _bounded,
    _check_text,
    _kind,
    _leaf_types,
)
from backend.service.jobs import JobRegistry, ProgressJob
from backend.service.limits import (
    JOINTS_FORMATS,
    MAX_COORDINATE,
    MAX_SEED,
    MAX_TEXT_CHARS,
)
from backend.service.schemas import GeneratedSample

if TYPE_CHECKING:
    from collections.abc import Callable

    import numpy as np

    from backend.follow_path import PathResult
    from backend.service.engine import Engine

MAX_PATH_POINTS = 4096  # Blender's Follow Path sends its curve at 5 cm spacing or coarser: 200 m and more
# Further than any locomotion covers in the 300 s a motion may last at a walk (1.2 m/s: ~310 m) or a
# jog; the real bound, the seconds the prompt's measured speed needs, is checked after its probe.
MAX_PATH_METRES = 1000.0
MAX_RUNNING_PATHS = 2
MAX_KEPT_PATH_JOBS = 16
JOB_ID = r"^[0-9a-f]{32}$"
CANCEL_WAIT_SECONDS = 30  # the segment in flight is finished first (a forward pass cannot be interrupted)


def _points(value: Any) -> "np.ndarray":
    """[[x, z] | [x, y, z], ...] -> (N, 2 or 3) float64, checked (the first bad point named)."""
    import numpy as np

    from backend.motion.path_follow import ground_path, path_length

    if not isinstance(value, list):
        raise ValueError(f"must be a list of points [x, z] or [x, y, z]; got {_kind(value)}")
    if not 2 <= len(value) <= MAX_PATH_POINTS:
        raise ValueError(f"give 2 to {MAX_PATH_POINTS} points; got {len(value)}")
    kinds = _leaf_types(value, 2)
    if kinds is None or not kinds <= {float, int}:
        for index, point in enumerate(value):
            if not isinstance(point, list):
                raise ValueError(f"point {index} is {_kind(point)}, not a list [x, z] or [x, y, z]")
            bad = next((v for v in point if type(v) not in (float, int)), None)
            if bad is not None or not point:
                raise ValueError(f"point {index} holds {_kind(bad) if point else 'nothing'}; coordinates are numbers")
    width = len(value[0])
    for index, point in enumerate(value):
        if len(point) not in (2, 3) or len(point) != width:
            raise ValueError(
                f"point {index} has {len(point)} values; every point is [x, z] or [x, y, z], as wide "
                f"as point 0 ({width})"
            )
    try:
        array = np.array(value, dtype=np.float64)
    except OverflowError:  # an integer past any float
        raise ValueError(f"coordinates must be within ±{MAX_COORDINATE:g} m; one is far beyond") from None
    within = np.abs(array) <= MAX_COORDINATE  # also False for NaN (json.loads reads NaN and Infinity)
    if not within.all():
        index = int(np.flatnonzero(~within.all(axis=1))[0])
        word = "NaN or inf" if not np.isfinite(array[index]).all() else f"a coordinate beyond ±{MAX_COORDINATE:g} m"
        raise ValueError(f"point {index} holds {word}")
    ground_path(array)  # at least 2 distinct points (its ValueError says so)
    length = path_length(array)
    if length > MAX_PATH_METRES:
        raise ValueError(
            f"the path is {length:.1f} m long; at most {MAX_PATH_METRES:g} m (and no longer than the "
            "prompt's locomotion covers in 300 s)"
        )
    return array


def _ground_schema() -> dict:
    number = {"type": "number", "minimum": -MAX_COORDINATE, "maximum": MAX_COORDINATE}
    point = {"type": "array", "items": number, "minItems": 2, "maxItems": 3}
    return {"type": "array", "items": point, "minItems": 2, "maxItems": MAX_PATH_POINTS}


PathPoints = Annotated[
    Any,
    PlainValidator(_points),
    WithJsonSchema(
        {
            **_ground_schema(),
            "description": f"the path: a polyline on the ground in the joints' frame (Y up, metres), [x, z] pairs or "
            f"[x, y, z] points (y ignored), every point as wide as the first; 2 to {MAX_PATH_POINTS} points, "
            f"at least 2 distinct, at most {MAX_PATH_METRES:g} m long. The motion starts at the first point "
            "facing along the path",
        }
    ),
]


class PathRequest(BaseModel):
    model_config = {"extra": "forbid"}

    text: str = Field(
        ...,
        description=f'the locomotion, 1 to {MAX_TEXT_CHARS} characters: "a person walks", '
        '"someone jogs", "an old man walks slowly" (a prompt that does not '
        "travel is refused)",
        json_schema_extra=TEXT_SCHEMA,
    )
    points: PathPoints = Field(...)
    seed: _bounded(ge=0, le=MAX_SEED) = Field(0, description="the speed probe's seed; segment i uses seed + 1000 i")
    guidance: GuidanceOption = None
    iterations: IterationsOption = None
    foot_lock: StrictBool = Field(
        True,
        description="pin planted feet where they landed, after the warp onto the "
        "path (on the generated motion's own contacts); fitted onto the "
        "bundle's skeleton either way",
    )
    joints_format: JointsFormatOption = "list"

    @field_validator("text")
    @classmethod
    def _text(cls, value: str):
        return _check_text(value)


class PathResponse(BaseModel):
    fps: float
    frames: int
    text: str
    guidance: float
    iterations: int
    foot_lock: bool
    joints_format: Literal["list", "base64"] = "list"
    path_length: float = Field(..., description="metres along the path")
    speed: float = Field(..., description="the prompt's steady speed on its probe clip, m/s")
    seconds: float = Field(
        ...,
        description="seconds of locomotion generated (frames / fps of them are used: "
        "the motion is cut where it reaches the path's end)",
    )
    reached_end: bool = Field(..., description="whether the motion covers the whole path")
    samples: list[GeneratedSample] = Field(..., description="one: the motion on the path (seed: the request's)")


class PathJobState(BaseModel):
    id: str
    status: Literal["running", "done", "failed", "cancelled"]
    done: int = Field(..., description="steps made: the speed probe, then each segment of locomotion")
    total: int = Field(..., description="steps known so far (a motion that falls short is generated once more)")
    error: Optional[str] = None
    result: Optional[PathResponse] = Field(
        None, description='with status "done": the motion, as POST /v1/path answers it'
    )


BODY_MODELS = (PathRequest,)
JOB_ID_PARAM = Annotated[str, PathParam(pattern=JOB_ID, description="a path job's id")]
UNKNOWN_JOB = {
    404: _problem(f"no such path job (or it was dropped: the most recent {MAX_KEPT_PATH_JOBS} finished ones are kept)")
}
# the first word of a follow_path / sequence error -> the request field it is about
_ERROR_FIELDS = {"prompt": "text", "text": "text", "path": "points", "guidance": "guidance", "iterations": "iterations"}


@contextmanager
def _path_errors():
    """No usable t2m stage: 409; what the models cannot make of a valid request (a prompt that does
    not travel, a path that needs more than 300 s at its speed): 422 on its field."""
    from backend.service.engine import StageMissingError

    try:
        yield
    except StageMissingError as error:
        raise HTTPException(409, detail=f"t2m: {error}") from None
    except ValueError as error:
        message = str(error)
        first = message.split(maxsplit=1)[0].rstrip(":") if message else ""
        field = _ERROR_FIELDS.get(first, "points")
        raise RequestValidationError([{"loc": ("body", field), "msg": message, "type": "value_error"}]) from None


def _made(
    engine: Engine,
    request: PathRequest,
    progress: Callable[[int, int], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
):
    """(PathResult, guidance, iterations)."""
    from backend.follow_path import generate_path_follow

    with _path_errors():
        defaults = engine.generation_defaults()
        result = generate_path_follow(
            engine,
            request.text,
            request.points,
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


def path_json(result: PathResult, request: PathRequest, guidance: float, iterations: int) -> str:
    """The answer's JSON text, written directly as /v1/generate's is."""
    from types import SimpleNamespace

    if request.joints_format not in JOINTS_FORMATS:
        raise ValueError(f"joints_format must be one of {JOINTS_FORMATS}; got {request.joints_format!r}")
    head = json.dumps(
        {
            "fps": result.fps,
            "frames": int(len(result.joints)),
            "text": request.text,
            "guidance": guidance,
            "iterations": iterations,
            "foot_lock": request.foot_lock,
            "joints_format": request.joints_format,
            "path_length": round(float(result.path_length), 6),
            "speed": round(float(result.speed), 6),
            "seconds": round(float(result.seconds), 6),
            "reached_end": bool(result.reached_end),
        }
    )
    sample = SimpleNamespace(seed=request.seed, joints=result.joints, fit=result.fit, match=None)
    return head[:-1] + f',"samples":[{_sample_json(sample, request.joints_format)}]}}'


class PathJob(ProgressJob):
    """A path being followed on its own thread (POST /v1/path/jobs): `done` counts its steps."""

    def __init__(self, key: str, request: PathRequest):
        super().__init__(key, total=1)
        self.request = request  # the result: (PathResult, guidance, iterations) once done

    def make(self, engine: Engine) -> None:
        from backend.sequence import SequenceCancelled

        def progress(done: int, total: int) -> None:
            self.done, self.total = done, total

        def work():
            made = _made(engine, self.request, progress, self.cancel.is_set)
            if self.cancel.is_set():  # finished meanwhile: nothing of a cancelled path is kept
                raise SequenceCancelled()
            return made

        self.run(work, cancelled=(SequenceCancelled,))

    def result_json(self) -> str:
        result, guidance, iterations = self.result
        return path_json(result, self.request, guidance, iterations)


def path_jobs() -> JobRegistry[PathJob]:
    """The service's path jobs: at most MAX_RUNNING_PATHS running, the most recent MAX_KEPT_PATH_JOBS
    finished ones kept."""
    return JobRegistry(
        unknown=lambda job_id: f"path: no job {job_id!r} (the most recent {MAX_KEPT_PATH_JOBS} finished ones are kept)",
        max_running=MAX_RUNNING_PATHS,
        busy=lambda running: (
            f"path: {running} paths are being followed already (at most {MAX_RUNNING_PATHS}); "
            "wait for one or cancel it (DELETE /v1/path/jobs/{id})"
        ),
        max_kept=MAX_KEPT_PATH_JOBS,
    )
