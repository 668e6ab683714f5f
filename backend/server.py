"""The local HTTP service: `python -m backend serve [--host 127.0.0.1] [--port 0] [--bundle DIR]`.

FastAPI on uvicorn, bound to loopback only, one random bearer token per launch. When it is ready to
accept connections it prints exactly one JSON line `{"port": ..., "token": ...}` on stdout (the
models keep loading in the background; /v1/health says when they are ready, other endpoints answer
503 until then). It stops cleanly on SIGTERM and by itself when its parent process (Blender) dies.

Errors: 401 without or with a wrong token; 422 for any invalid request (a missing field, a wrong
type, empty or over-long text, joints of the wrong shape, too many frames or seconds, too many
samples, NaN, non-JSON), with `detail` listing each problem and `error` one line naming the field;
404 for an unknown library; 409 for generate / inpaint when the bundle has no t2m stage and for
caption when it has no m2t stage (or its captioner cannot load); 413 for bodies over 32 MB; 503
while loading.

Captions: POST /v1/caption {joints: (T, 22, 3) | [(T, 22, 3), ...]} or {features: (T, 263) | [...]},
optional beams (1 = greedy; default the bundle's) and max_new_tokens -> {captions: [one per motion],
beams, max_new_tokens}; at most 16 motions of at most 196 frames each.

Generation: POST /v1/generate {text, seconds | frames, seed, guidance, iterations, samples, rank,
foot_lock} -> {fps, frames, text, guidance, iterations, foot_lock, samples: [{seed, joints: [T][22][3],
fit}]} ("rank": true puts the samples best first by LaMP's text-motion match, each with its "match"
cosine); POST /v1/inpaint adds {joints, keep: [[start, end], ...]} ("continue": keep the input's
frames and make a longer clip; "in-between": keep both ends; the kept frames come back exactly as
sent). Every motion is fitted onto the bundle's skeleton (rigid bones; each sample's "fit" says how
far that moved its hands and feet, metres) and its planted feet are locked unless "foot_lock": false.
With "joints_format": "list" (the default) joints are nested
lists rounded to 0.01 mm (written as e.g. -123e-5); with "base64" each sample's joints are the
base64 of its little-endian float32 (T, J, 3) bytes, unrounded, with "shape": [T, J, 3] beside
them: about a third of the bytes and no number parsing on the client.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import socket
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Literal, Optional, Union

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field, StrictFloat, StrictInt, field_validator, model_validator
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.text_checks import encoding_problem, text_problem

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
MAX_TEXT_CHARS = 300
MAX_FRAMES = 196  # 9.8 s at 20 fps
MAX_BODY_BYTES = 32 * 1024 * 1024
MAX_K = 100
MAX_SAMPLES = 16
MAX_SECONDS = MAX_FRAMES / 20.0
MAX_SEED = 2**32 - 1
MAX_ITERATIONS = 100
MAX_GUIDANCE = 50.0
MAX_KEEP_RANGES = 8
MAX_CAPTION_MOTIONS = 16
MAX_BEAMS = 8
MAX_CAPTION_TOKENS = 64
JOINT_DECIMALS = 5  # 0.01 mm: far below what a rig can show, and half the JSON of full floats
JOINTS_FORMATS = ("list", "base64")
LIBRARY_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$"
PARENT_POLL_SECONDS = 1.0
MAX_COORDINATE = 1e4  # metres (joints) or feature units: far past any motion; keeps float32 and the JSON exact
MAX_REPORTED_ERRORS = 20  # a body of a million wrong numbers gets a short answer, not one line per number


class HostNotAllowed(ValueError):
    """The service binds loopback only: it holds no user accounts and its token travels in clear."""


# -- request bodies -------------------------------------------------------------------------------
def _check_joints(joints: list, num_joints: int = 22) -> list:
    frames = len(joints)
    if frames < 2:
        raise ValueError(f"needs at least 2 frames; got {frames}")
    if frames > MAX_FRAMES:
        raise ValueError(f"at most {MAX_FRAMES} frames ({MAX_FRAMES / 20:.1f} s); got {frames}")
    for t, frame in enumerate(joints):
        if len(frame) != num_joints or any(len(joint) != 3 for joint in frame):
            raise ValueError(f"must have shape (T, {num_joints}, 3); frame {t} is not {num_joints} x 3")
        # one pass in the common case: the bound also fails for NaN and inf, then says which it was
        if not all(-MAX_COORDINATE <= v <= MAX_COORDINATE for joint in frame for v in joint):
            if not all(math.isfinite(v) for joint in frame for v in joint):
                raise ValueError(f"must be finite; frame {t} holds NaN or inf")
            raise ValueError(f"coordinates must be within ±{MAX_COORDINATE:g} m; frame {t} holds one beyond")
    return joints


class MotionQuery(BaseModel):
    model_config = {"extra": "forbid"}

    text: Optional[str] = Field(None, description=f"1 to {MAX_TEXT_CHARS} characters")
    joints: Optional[list[list[list[StrictFloat]]]] = Field(
        None, description=f"global joint positions (T, 22, 3), Y-up, metres, 2 <= T <= {MAX_FRAMES}, finite")

    @field_validator("text")
    @classmethod
    def _text(cls, value):
        return None if value is None else _check_text(value)

    @field_validator("joints")
    @classmethod
    def _joints(cls, value):
        return None if value is None else _check_joints(value)

    @model_validator(mode="after")
    def _one_of(self):
        if (self.text is None) == (self.joints is None):
            raise ValueError("give exactly one of 'text' or 'joints'")
        return self


def _check_text(value: str) -> str:
    problem = text_problem(value)
    if problem is not None:
        raise ValueError(problem)
    if len(value) > MAX_TEXT_CHARS:
        raise ValueError(f"at most {MAX_TEXT_CHARS} characters; got {len(value)}")
    return value


class GenerateRequest(BaseModel):
    model_config = {"extra": "forbid"}

    text: str = Field(..., description=f"the prompt, 1 to {MAX_TEXT_CHARS} characters")
    seconds: Optional[float] = Field(None, gt=0, le=MAX_SECONDS, allow_inf_nan=False, strict=True,
                                     description=f"length in seconds (rounded to 4 frames), at most {MAX_SECONDS:g}")
    frames: Optional[int] = Field(None, ge=4, le=MAX_FRAMES, strict=True, description=f"length in frames: a multiple of 4, at most {MAX_FRAMES}")
    seed: int = Field(0, ge=0, le=MAX_SEED, strict=True, description="sample i uses seed + i")
    guidance: Optional[float] = Field(None, ge=0, le=MAX_GUIDANCE, allow_inf_nan=False, strict=True,
                                      description="eq. 4's alpha (0 = purely conditional); default from the bundle")
    iterations: Optional[int] = Field(None, ge=1, le=MAX_ITERATIONS, strict=True, description="decoding iterations; default from the bundle")
    samples: int = Field(1, ge=1, le=MAX_SAMPLES, strict=True, description=f"motions to generate, at most {MAX_SAMPLES}")
    rank: bool = Field(False, description="order the samples best first by LaMP's match to the text, "
                                          "each with its 'match' cosine")
    foot_lock: bool = Field(True, strict=True,
                            description="pin planted feet where they landed (the generated feet slide); the motion "
                                        "is fitted onto the bundle's skeleton either way")
    joints_format: Literal["list", "base64"] = Field(
        "list", description='how the response carries each sample\'s joints: "list" = nested [T][J][3] numbers '
                            'rounded to 0.01 mm; "base64" = base64 of little-endian float32 (T, J, 3) bytes '
                            '(unrounded) with the sample\'s "shape"')

    @field_validator("text")
    @classmethod
    def _text(cls, value):
        return _check_text(value)

    @field_validator("frames")
    @classmethod
    def _frames(cls, value):
        if value is not None and value % 4:
            raise ValueError(f"must be a multiple of 4; got {value}")
        return value

    @model_validator(mode="after")
    def _one_length(self):
        if self.seconds is not None and self.frames is not None:
            raise ValueError("give at most one of 'seconds' or 'frames'")
        return self


class InpaintRequest(GenerateRequest):
    joints: list[list[list[StrictFloat]]] = Field(
        ..., description=f"the input motion: global joint positions (T, 22, 3), 2 <= T <= {MAX_FRAMES}, finite")
    keep: list[list[StrictInt]] = Field(..., min_length=1, max_length=MAX_KEEP_RANGES,
                                  description="frame ranges [start, end) of the input to keep: [[0, T]] continues "
                                              "the input, [[0, a], [b, T]] fills in between")
    align: bool = Field(True, description="place the output so that its kept frames sit on the input's")

    @field_validator("joints")
    @classmethod
    def _joints(cls, value):
        return _check_joints(value)

    @field_validator("keep")
    @classmethod
    def _keep(cls, value):
        for i, pair in enumerate(value):
            if len(pair) != 2 or not 0 <= pair[0] < pair[1] <= MAX_FRAMES:
                raise ValueError(f"range {i} must be [start, end] with 0 <= start < end <= {MAX_FRAMES}; got {pair}")
        return value


JointsClip = list[list[list[StrictFloat]]]
FeaturesClip = list[list[StrictFloat]]


def _as_clips(value: list, clip_depth: int) -> list:
    """A motion or a list of motions -> a list of motions, told apart by how deep the first
    number sits (a clip of joints nests 3 lists deep, features 2)."""
    depth, first = 0, value
    while isinstance(first, list) and first:
        first, depth = first[0], depth + 1
    return value if depth == clip_depth + 1 else [value]


def _check_features(features: list) -> list:
    frames = len(features)
    if not 1 <= frames <= MAX_FRAMES:
        raise ValueError(f"needs 1 to {MAX_FRAMES} frames; got {frames}")
    width = len(features[0])
    for t, row in enumerate(features):
        if len(row) != width or not width:
            raise ValueError(f"must have shape (T, F); frame {t} has {len(row)} values, frame 0 {width}")
        if not all(-MAX_COORDINATE <= v <= MAX_COORDINATE for v in row):  # one pass, as in _check_joints
            if not all(math.isfinite(v) for v in row):
                raise ValueError(f"must be finite; frame {t} holds NaN or inf")
            raise ValueError(f"values must be within ±{MAX_COORDINATE:g}; frame {t} holds one beyond")
    return features


class CaptionRequest(BaseModel):
    model_config = {"extra": "forbid"}

    joints: Optional[Union[JointsClip, list[JointsClip]]] = Field(
        None, description=f"one motion (T, 22, 3) of global joint positions (Y-up, metres, 2 <= T <= {MAX_FRAMES}, "
                          f"finite) or a list of up to {MAX_CAPTION_MOTIONS}")
    features: Optional[Union[FeaturesClip, list[FeaturesClip]]] = Field(
        None, description=f"one motion (T, 263) of HumanML3D features (denormalised, T <= {MAX_FRAMES}) or a list of "
                          f"up to {MAX_CAPTION_MOTIONS}")
    beams: Optional[int] = Field(None, ge=1, le=MAX_BEAMS, strict=True,
                                 description="beam search width, 1 = greedy; default the bundle's. With beams, "
                                             "LaMP picks among the beams and the bundle's sampled captions")
    max_new_tokens: Optional[int] = Field(None, ge=1, le=MAX_CAPTION_TOKENS, strict=True,
                                          description="caption length limit in tokens; default the bundle's")

    @field_validator("joints")
    @classmethod
    def _joints(cls, value):
        return None if value is None else cls._each(value, 3, _check_joints)

    @field_validator("features")
    @classmethod
    def _features(cls, value):
        return None if value is None else cls._each(value, 2, _check_features)

    @staticmethod
    def _each(value: list, clip_depth: int, check) -> list:
        clips = _as_clips(value, clip_depth)
        if not 1 <= len(clips) <= MAX_CAPTION_MOTIONS:
            raise ValueError(f"give 1 to {MAX_CAPTION_MOTIONS} motions; got {len(clips)}")
        for i, clip in enumerate(clips):
            try:
                check(clip)
            except (TypeError, IndexError):
                # nesting that only an empty list makes ambiguous, e.g. [[[]]]: not a motion of numbers
                error = ValueError(f"must be a motion of numbers, {clip_depth} lists deep, or a list of them")
                raise ValueError(f"motion {i}: {error}" if len(clips) > 1 else str(error)) from None
            except ValueError as error:
                raise ValueError(f"motion {i}: {error}" if len(clips) > 1 else str(error)) from None
        return clips

    @model_validator(mode="after")
    def _one_of(self):
        if (self.joints is None) == (self.features is None):
            raise ValueError("give exactly one of 'joints' or 'features'")
        return self


class CaptionResponse(BaseModel):
    captions: list[str] = Field(..., description="one caption per motion, in order")
    beams: int
    max_new_tokens: int


class GeneratedSample(BaseModel):
    seed: int
    joints: Union[list[list[list[StrictFloat]]], str] = Field(
        ..., description='(T, 22, 3) global joint positions, Y-up, metres: nested lists, or with joints_format '
                         '"base64" the base64 of their little-endian float32 bytes (C order)')
    shape: Optional[list[int]] = Field(None, description='with joints_format "base64": [T, J, 3] of the decoded array')
    match: Optional[float] = Field(None, description="with rank: LaMP's text-motion cosine to the prompt")
    fit: Optional[dict[str, float]] = Field(
        None, description="how far fitting onto the bundle's skeleton moved the generated frames' wrists (hand_median, "
                          "hand_p95) and ankles and toes (foot_median, foot_p95), metres, and the fraction of limb "
                          "frames whose wrist or ankle was out of reach (unreachable_fraction)")


class GenerateResponse(BaseModel):
    fps: float
    frames: int
    text: str
    guidance: float
    iterations: int
    foot_lock: bool = Field(True, description="whether planted feet were locked")
    joints_format: Literal["list", "base64"] = "list"
    samples: list[GeneratedSample]


class SearchRequest(MotionQuery):
    library: str = Field(..., pattern=LIBRARY_NAME, description="a library name (a folder under --library-root)")
    k: int = Field(5, ge=1, le=MAX_K, strict=True)


class NewMotion(BaseModel):
    model_config = {"extra": "forbid"}

    id: str = Field(..., pattern=LIBRARY_NAME)
    joints: list[list[list[StrictFloat]]] = Field(..., description=f"(T, 22, 3), 2 <= T <= {MAX_FRAMES}, finite")
    captions: list[str] = Field(default_factory=list, max_length=16)
    tags: list[str] = Field(default_factory=list, max_length=32)

    @field_validator("joints")
    @classmethod
    def _joints(cls, value):
        return _check_joints(value)

    @field_validator("captions", "tags")
    @classmethod
    def _texts(cls, values):
        for i, value in enumerate(values):  # stored as given (an empty caption included), so it must encode
            problem = encoding_problem(value)
            if problem is not None:
                raise ValueError(f"item {i} {problem}")
        return values


class AddRequest(BaseModel):
    model_config = {"extra": "forbid"}

    motions: list[NewMotion] = Field(..., min_length=1, max_length=64)


class CreateRequest(BaseModel):
    model_config = {"extra": "forbid"}

    name: str = Field(..., pattern=LIBRARY_NAME)


class Hit(BaseModel):
    id: str
    score: float = Field(..., description="cosine of the query's LaMP embedding with the motion's pooled embedding")
    caption: str


class SearchResponse(BaseModel):
    hits: list[Hit]


class EmbedResponse(BaseModel):
    kind: str  # "text": (D,) ; "motion": (Q, D) per-query
    embedding: list


# -- the application ------------------------------------------------------------------------------
class ServiceState:
    """The engine (loaded in the background) and the opened libraries."""

    def __init__(self, bundle: str | None, library_root: str | None, batching: bool = True, precision: str = "fp32"):
        self.bundle_arg = bundle
        self.batching = batching
        self.precision = precision
        self.library_root = Path(library_root) if library_root else None
        self.engine = None
        self.status = "loading"
        self.error: str | None = None
        self._libraries: dict[str, tuple[float, object]] = {}
        self._lock = threading.Lock()

    def load(self) -> None:
        from backend.engine import Engine, default_bundle_path

        try:
            engine = Engine(self.bundle_arg or default_bundle_path(), batching=self.batching, precision=self.precision)
            engine.warm_up()
            self.engine, self.status = engine, "ready"
        except Exception as error:  # reported through /v1/health; the service stays up to say so
            self.status, self.error = "error", f"{type(error).__name__}: {error}"

    def ready_engine(self):
        if self.engine is None:
            raise HTTPException(503, detail=f"the models are {self.status}" + (f": {self.error}" if self.error else ""))
        return self.engine

    def library(self, name: str):
        from backend.library import MANIFEST, LibraryError, open_library

        engine = self.ready_engine()
        if (self.library_root is None or not re.match(LIBRARY_NAME, name)
                or not (self.library_root / name / MANIFEST).is_file()):
            raise HTTPException(404, detail=f"library: no library named {name!r}")
        path = self.library_root / name
        stamp = (path / MANIFEST).stat().st_mtime_ns
        with self._lock:
            cached = self._libraries.get(name)
            if cached is None or cached[0] != stamp:
                try:
                    library = open_library(path, engine)
                except LibraryError as error:
                    raise HTTPException(409, detail=f"library: {error}") from None
                cached = ((path / MANIFEST).stat().st_mtime_ns, library)
                self._libraries[name] = cached
            return cached[1]

    def library_names(self) -> list[str]:
        from backend.library import MANIFEST

        if self.library_root is None or not self.library_root.is_dir():
            return []
        return sorted(p.name for p in self.library_root.iterdir() if (p / MANIFEST).is_file())


def _one_line(errors: list[dict]) -> str:
    parts = []
    for error in errors:
        # loc is ("body", field, ...); JSON errors give a character offset instead of a field
        location = ".".join(str(x) for x in error.get("loc", ())[1:] if isinstance(x, str)) or "body"
        message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{location}: {message}")
    return "; ".join(parts)


UNAUTHORISED = "authorization: missing or wrong bearer token"


def token_matches(given: str, token: str) -> bool:
    """Constant-time comparison of a presented bearer token with the launch token."""
    return secrets.compare_digest(given.encode("utf-8", "surrogatepass"), token.encode())


def _bearer_token(scope) -> str | None:
    for name, value in scope.get("headers") or []:
        if name == b"authorization":
            scheme, _, credentials = value.decode("latin-1").partition(" ")
            return credentials.strip() if scheme.lower() == "bearer" else None
    return None


class TokenRequired:
    """ASGI middleware, outermost: a request without the launch token is answered 401 before its
    body is read or parsed, so neither a 413 nor a 422 tells an unauthorised caller anything."""

    def __init__(self, app, token: str, drain_limit: int):
        self.app, self.token, self.drain_limit = app, token, drain_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = _bearer_token(scope)
        if given is not None and token_matches(given, self.token):
            return await self.app(scope, receive, send)
        await _drain(receive, self.drain_limit)
        body = json.dumps({"detail": UNAUTHORISED, "error": UNAUTHORISED}).encode()
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"www-authenticate", b"Bearer")]})
        await send({"type": "http.response.body", "body": body})


async def _drain(receive, limit: int | None = None) -> None:
    """Read the rest of the body (at most `limit` bytes): a client that is still sending would
    otherwise see a broken pipe instead of the answer."""
    received = 0
    while limit is None or received <= limit:
        message = await receive()
        if message["type"] != "http.request" or not message.get("more_body", False):
            return
        received += len(message.get("body", b""))


class BodyLimit:
    """ASGI middleware: 413 for bodies over the limit, by Content-Length or, for a streamed body,
    once more than the limit has arrived (the body is read here first, then handed on whole)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit():
            if int(length) > self.limit:
                await _drain(receive)
                return await self._reject(send)
            return await self.app(scope, receive, send)  # the server stops at Content-Length
        # No length given (chunked): read it here, so that going over the limit is a 413 and not an
        # error inside the framework's own body reading.
        parts, received = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            parts.append(message.get("body", b""))
            received += len(parts[-1])
            if received > self.limit:
                await _drain(receive)
                return await self._reject(send)
            if not message.get("more_body", False):
                break
        whole = {"type": "http.request", "body": b"".join(parts), "more_body": False}
        handed = False

        async def replay():
            nonlocal handed
            if not handed:
                handed = True
                return whole
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, send):
        body = json.dumps({"detail": f"body: larger than the limit of {self.limit // (1024 * 1024)} MB",
                           "error": "body: too large"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


@contextmanager
def _motion_errors_as_422():
    """Motions that pass the schema but not the motion math (e.g. too short to encode) are the
    client's error: 422 on the joints field, like every other validation failure."""
    try:
        yield
    except ValueError as error:
        raise RequestValidationError([{"loc": ("body", "joints"), "msg": str(error), "type": "value_error"}]) from None


@contextmanager
def _generation_errors(field: str = "body"):
    """The bundle without a t2m stage is a 409; a request the models cannot serve (a length the
    length estimator must guess but cannot, kept ranges past the input) a 422 on its field."""
    from backend.engine import StageMissingError

    try:
        yield
    except StageMissingError as error:
        raise HTTPException(409, detail=f"t2m: {error}") from None
    except ValueError as error:
        message = str(error)
        named = message.split(maxsplit=1)[0].rstrip(":").split("[", 1)[0] if message else ""
        location = named if named in ("text", "seconds", "frames", "keep", "joints", "guidance", "iterations") else field
        raise RequestValidationError([{"loc": ("body", location), "msg": message, "type": "value_error"}]) from None


@contextmanager
def _caption_errors(field: str):
    """No m2t stage (or a captioner that cannot load) is a 409; a motion the models cannot take
    (too short, features of the wrong width) a 422 on its field."""
    from backend.bundle import BundleError
    from backend.engine import StageMissingError

    try:
        yield
    except StageMissingError as error:
        raise HTTPException(409, detail=f"m2t: {error}") from None
    except BundleError as error:
        raise HTTPException(409, detail=f"m2t: the bundle cannot caption: {error}") from None
    except ValueError as error:
        raise RequestValidationError([{"loc": ("body", field), "msg": str(error), "type": "value_error"}]) from None


def joints_json(joints) -> str:
    """(T, J, 3) joints -> the JSON text of [T][J][3] numbers in metres, rounded to 0.01 mm.

    Written as integers in units of 1e-5 with an exponent ("-123e-5", valid JSON numbers): Python's
    json module spends most of a response's time in float repr, which this avoids (about 2x faster
    for a 196-frame clip)."""
    import numpy as np

    units = np.round(np.asarray(joints, dtype=np.float64) * 10**JOINT_DECIMALS).astype(np.int64)
    per_point = f"[%de-{JOINT_DECIMALS},%de-{JOINT_DECIMALS},%de-{JOINT_DECIMALS}]"
    frames = units.reshape(len(units), -1, 3).tolist()
    return "[" + ",".join("[" + ",".join(per_point % tuple(p) for p in frame) + "]" for frame in frames) + "]"


def joints_base64(joints) -> tuple[str, list[int]]:
    """(T, J, 3) joints -> (base64 of their little-endian float32 bytes in C order, [T, J, 3])."""
    import base64

    import numpy as np

    array = np.ascontiguousarray(joints, dtype="<f4")
    return base64.b64encode(array.tobytes()).decode("ascii"), list(array.shape)


def _sample_json(sample, joints_format: str) -> str:
    extra = "" if sample.match is None else f',"match":{float(sample.match):.6f}'
    if sample.fit is not None:
        extra += ',"fit":' + json.dumps({k: round(float(v), 6) for k, v in sample.fit.items()})
    if joints_format == "base64":
        data, shape = joints_base64(sample.joints)
        return f'{{"seed":{int(sample.seed)},"joints":"{data}","shape":{json.dumps(shape)}{extra}}}'
    return f'{{"seed":{int(sample.seed)},"joints":{joints_json(sample.joints)}{extra}}}'


def _generation_response(engine, generation, joints_format: str = "list") -> Response:
    if joints_format not in JOINTS_FORMATS:
        raise ValueError(f"joints_format must be one of {JOINTS_FORMATS}; got {joints_format!r}")
    head = json.dumps({"fps": engine.bundle.fps, "frames": generation.frames, "text": generation.text,
                       "guidance": generation.guidance, "iterations": generation.iterations,
                       "foot_lock": generation.foot_lock, "joints_format": joints_format})
    samples = ",".join(_sample_json(s, joints_format) for s in generation.samples)
    return Response(content=head[:-1] + f',"samples":[{samples}]}}', media_type="application/json")


GENERATION_RESPONSES = {409: {"description": "the bundle has no t2m stage"}, 503: {"description": "models loading"},
                        413: {"description": "body over 32 MB"}, 401: {"description": "missing or wrong token"}}


def create_app(state: ServiceState, token: str) -> FastAPI:
    # FastAPI's schema and docs pages would answer without the token: off, and the schema is served
    # at /v1/openapi.json behind it like every other route.
    app = FastAPI(title="LaMP backend", version="1", docs_url=None, redoc_url=None, openapi_url=None,
                  description="Local service for the LaMP Blender extension. Every endpoint needs "
                              "`Authorization: Bearer <token>` (printed at launch). Invalid requests get 422.")
    bearer = HTTPBearer(auto_error=False)

    async def authorised(credentials: Optional[HTTPAuthorizationCredentials] = Depends(bearer)) -> None:
        # (TokenRequired has already refused requests without the token; this documents the scheme
        # in the OpenAPI schema and guards an app mounted without the middleware)
        if credentials is None or not token_matches(credentials.credentials, token):
            raise HTTPException(401, detail=UNAUTHORISED, headers={"WWW-Authenticate": "Bearer"})

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, error: RequestValidationError):
        found = error.errors()
        errors = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in found[:MAX_REPORTED_ERRORS]]
        for e in errors:
            e["msg"] = str(e.get("msg", "")).removeprefix("Value error, ")
        line = _one_line(errors)
        if len(found) > MAX_REPORTED_ERRORS:
            line += f"; and {len(found) - MAX_REPORTED_ERRORS} more errors"
        return JSONResponse(status_code=422, content={"detail": errors, "error": line, "errors": len(found)})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        if error.status_code == 400:
            # FastAPI's own 400 for a body it cannot even decode (e.g. not UTF-8): answer it like every
            # other invalid body, a 422 naming the body.
            errors = [{"loc": ("body",), "msg": f"not valid JSON ({error.detail})", "type": "json_invalid"}]
            return JSONResponse(status_code=422, content={"detail": errors, "error": _one_line(errors)})
        return await http_exception_handler(request, error)

    @app.get("/v1/openapi.json", dependencies=[Depends(authorised)])
    async def openapi() -> dict:
        return app.openapi()

    # async: answered on the event loop, so a long caption or generation holding every worker thread
    # cannot make the service look dead to a client's short health timeout
    @app.get("/v1/health", dependencies=[Depends(authorised)])
    async def health() -> dict:
        body = {"status": state.status, "libraries": state.library_names()}
        if state.engine is not None:
            body["bundle"] = state.engine.info()
        if state.error:
            body["error"] = state.error
        return body

    @app.post("/v1/search", response_model=SearchResponse, dependencies=[Depends(authorised)],
              responses={404: {"description": "unknown library"}, 503: {"description": "models loading"}})
    def search(request: SearchRequest) -> SearchResponse:
        library = state.library(request.library)
        engine = state.ready_engine()
        import numpy as np

        with _motion_errors_as_422():
            if request.text is not None:
                hits = library.search_text(engine, request.text, k=request.k)
            else:
                hits = library.search_motion(engine, np.asarray(request.joints, dtype=np.float64), k=request.k)
        return SearchResponse(hits=[Hit(id=h.id, score=h.score, caption=h.caption) for h in hits])

    @app.post("/v1/embed", response_model=EmbedResponse, dependencies=[Depends(authorised)])
    def embed(request: MotionQuery) -> EmbedResponse:
        import numpy as np

        engine = state.ready_engine()
        if request.text is not None:
            return EmbedResponse(kind="text", embedding=engine.embed_text([request.text])[0].tolist())
        with _motion_errors_as_422():
            motion = engine.embed_motion([np.asarray(request.joints, dtype=np.float64)])[0]
        return EmbedResponse(kind="motion", embedding=motion.tolist())

    @app.post("/v1/generate", response_model=GenerateResponse, dependencies=[Depends(authorised)],
              responses=GENERATION_RESPONSES)
    def generate(request: GenerateRequest):
        engine = state.ready_engine()
        with _generation_errors("seconds"):
            generation = engine.generate([request.text], seconds=request.seconds, frames=request.frames,
                                         seed=request.seed, guidance=request.guidance, iterations=request.iterations,
                                         samples=request.samples, rank=request.rank, foot_lock=request.foot_lock)[0]
        # Written directly (`joints_json`): validating and encoding up to 16 x 196 x 22 x 3 floats the
        # generic way would cost more than a small model's generation; the schema still documents it.
        return _generation_response(engine, generation, request.joints_format)

    @app.post("/v1/inpaint", response_model=GenerateResponse, dependencies=[Depends(authorised)],
              responses=GENERATION_RESPONSES)
    def inpaint(request: InpaintRequest):
        import numpy as np

        engine = state.ready_engine()
        with _generation_errors("keep"):
            generation = engine.inpaint(request.text, np.asarray(request.joints, dtype=np.float64), request.keep,
                                        seconds=request.seconds, frames=request.frames, seed=request.seed,
                                        guidance=request.guidance, iterations=request.iterations,
                                        samples=request.samples, align=request.align, rank=request.rank,
                                        foot_lock=request.foot_lock)
        return _generation_response(engine, generation, request.joints_format)

    @app.post("/v1/caption", response_model=CaptionResponse, dependencies=[Depends(authorised)],
              responses={409: {"description": "the bundle has no m2t (captioning) stage"},
                         503: {"description": "models loading"}, 413: {"description": "body over 32 MB"},
                         401: {"description": "missing or wrong token"}})
    def caption(request: CaptionRequest) -> CaptionResponse:
        """Captions of one motion or a list of them (the m2t stage: LaMP query outputs -> the LLM)."""
        import numpy as np

        engine = state.ready_engine()
        field = "joints" if request.joints is not None else "features"
        motions = [np.asarray(m, dtype=np.float64) for m in (request.joints or request.features)]
        with _caption_errors(field):
            defaults = engine.caption_defaults()
            beams = defaults["beams"] if request.beams is None else request.beams
            tokens = defaults["max_new_tokens"] if request.max_new_tokens is None else request.max_new_tokens
            captions = engine.caption(motions, beams=beams, max_new_tokens=tokens)
        return CaptionResponse(captions=captions, beams=beams, max_new_tokens=tokens)

    @app.get("/v1/libraries", dependencies=[Depends(authorised)])
    def libraries() -> dict:
        return {"libraries": state.library_names()}

    @app.post("/v1/libraries", status_code=201, dependencies=[Depends(authorised)],
              responses={409: {"description": "the library exists"}})
    def create(request: CreateRequest) -> dict:
        from backend.library import LibraryExistsError, create_library

        engine = state.ready_engine()
        if state.library_root is None:
            raise HTTPException(404, detail="library: this service was started without --library-root")
        path = state.library_root / request.name
        try:
            create_library(path, engine, [])  # refuses, under the library's writer lock, one that exists
        except LibraryExistsError:
            raise HTTPException(409, detail=f"name: library {request.name!r} exists") from None
        return {"name": request.name, "count": 0}

    @app.post("/v1/libraries/{name}/motions", dependencies=[Depends(authorised)],
              responses={404: {"description": "unknown library"}, 409: {"description": "id exists"}})
    def add(name: str, request: AddRequest) -> dict:
        from backend.library import LibraryError

        library = state.library(name)
        engine = state.ready_engine()
        import numpy as np

        entries = [(m.id, np.asarray(m.joints, dtype=np.float64), m.captions, m.tags) for m in request.motions]
        with state._lock:
            with _motion_errors_as_422():
                try:
                    library = library.add_motions(engine, entries)
                except LibraryError as error:
                    raise HTTPException(409, detail=f"motions: {error}") from None
        return {"name": name, "count": len(library)}

    @app.get("/v1/libraries/{name}/motions/{item_id}", dependencies=[Depends(authorised)],
             responses={200: {"description": "{id, frames, fps, captions, tags, joints: [T][22][3]}"},
                        404: {"description": "unknown library or id, or the motion's file is gone"}})
    def motion(name: str, item_id: str):
        """One motion of a library as joints (features files are recovered to joints)."""
        import numpy as np

        from backend.library import load_item_motion
        from backend.motion.features import joints_from_features

        library = state.library(name)
        engine = state.ready_engine()
        item = next((i for i in library.items if i.id == item_id), None)
        if item is None:
            raise HTTPException(404, detail=f"id: {item_id!r} is not in library {name!r}")
        bundle = engine.bundle
        try:
            motion = load_item_motion(item).astype(np.float64)
            if motion.ndim == 3 and motion.shape[1:] == (bundle.num_joints, 3):
                joints = motion
            elif motion.ndim == 2 and motion.shape[1] == bundle.feature_dim:
                joints = joints_from_features(motion, bundle.skeleton)
            else:
                raise ValueError(f"shape {motion.shape} is neither joints nor features")
            if not np.all(np.isfinite(joints)):
                raise ValueError("it holds NaN or inf")
        except (OSError, ValueError) as error:
            raise HTTPException(404, detail=f"id: the motion file of {item_id!r} cannot be read ({error})") from None
        head = json.dumps({"id": item.id, "frames": int(len(joints)), "fps": item.fps, "captions": item.captions,
                           "tags": item.tags})
        return Response(content=head[:-1] + f',"joints":{joints_json(joints)}}}', media_type="application/json")

    @app.delete("/v1/libraries/{name}/motions/{item_id}", dependencies=[Depends(authorised)],
                responses={404: {"description": "unknown library or id"}})
    def remove(name: str, item_id: str) -> dict:
        from backend.library import UnknownIdsError

        library = state.library(name)
        try:
            with state._lock:
                library = library.remove([item_id])  # checks the id again under the writer lock
        except UnknownIdsError:  # e.g. removed meanwhile by a concurrent request
            raise HTTPException(404, detail=f"id: {item_id!r} is not in library {name!r}") from None
        return {"name": name, "count": len(library)}

    return app


def service_app(state: ServiceState, token: str):
    """The ASGI application `serve` runs: the token checked first, then the body's size, then the API."""
    return TokenRequired(BodyLimit(create_app(state, token), MAX_BODY_BYTES), token, MAX_BODY_BYTES)


# -- running ---------------------------------------------------------------------------------------
def bind_loopback(host: str, port: int) -> socket.socket:
    if host not in LOOPBACK_HOSTS:
        raise HostNotAllowed(f"--host {host!r} refused: the service binds only to loopback ({', '.join(LOOPBACK_HOSTS)})")
    family = socket.AF_INET6 if host == "::1" else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("::1" if family == socket.AF_INET6 else "127.0.0.1", port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _process_alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) would send CTRL_C_EVENT there
        return _windows_process_alive(pid)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _windows_process_alive(pid: int) -> bool:
    import ctypes

    synchronize, wait_timeout, access_denied = 0x00100000, 0x102, 5
    kernel32 = ctypes.windll.kernel32
    handle = kernel32.OpenProcess(synchronize, False, pid)
    if not handle:
        return kernel32.GetLastError() == access_denied  # exists, owned by someone else
    try:
        return kernel32.WaitForSingleObject(handle, 0) == wait_timeout  # not yet signalled: running
    finally:
        kernel32.CloseHandle(handle)


def _watch_parent(server, parent: int, watched: int | None = None) -> None:
    """Ask the server to stop when the process that launched us is gone (we were re-parented), or
    when the `watched` process (--parent-pid, e.g. Blender behind a launcher) has exited."""
    while not server.should_exit:
        if os.getppid() != parent or (watched is not None and not _process_alive(watched)):
            server.should_exit = True
            return
        time.sleep(PARENT_POLL_SECONDS)


def _announce_when_started(server, port: int, token: str) -> None:
    while not server.started and not server.should_exit:
        time.sleep(0.02)
    if server.started:
        sys.stdout.write(json.dumps({"port": port, "token": token}) + "\n")
        sys.stdout.flush()


def serve(host: str = "127.0.0.1", port: int = 0, bundle: str | None = None, libraries: str | None = None,
          batching: bool = True, parent_pid: int | None = None, precision: str = "fp32") -> int:
    """Run until SIGTERM / SIGINT, or until the launching process (or `parent_pid`) is gone."""
    import uvicorn

    from backend.generation import check_precision

    if parent_pid is not None and not _process_alive(parent_pid):
        raise ValueError(f"--parent-pid {parent_pid}: no such process")
    check_precision(precision, "--precision")
    sock = bind_loopback(host, port)
    token = secrets.token_urlsafe(32)
    state = ServiceState(bundle, libraries, batching=batching, precision=precision)
    app = service_app(state, token)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
    server = uvicorn.Server(config)
    threading.Thread(target=state.load, name="load-models", daemon=True).start()
    threading.Thread(target=_watch_parent, args=(server, os.getppid(), parent_pid), name="watch-parent",
                     daemon=True).start()
    threading.Thread(target=_announce_when_started, args=(server, sock.getsockname()[1], token),
                     name="announce", daemon=True).start()
    server.run(sockets=[sock])
    return 0
