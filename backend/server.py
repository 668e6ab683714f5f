"""The local HTTP service: `python -m backend serve [--host 127.0.0.1] [--port 0] [--bundle DIR]`.

FastAPI on uvicorn, bound to loopback only, one random bearer token per launch. When it is ready to
accept connections it prints exactly one JSON line `{"port": ..., "token": ...}` on stdout (the
models keep loading in the background; /v1/health says when they are ready, other endpoints answer
503 until then). It stops cleanly on SIGTERM, and within 3 s of its parent process's (Blender's)
death whatever it is running.

Guards, outermost first: a Host header that is not a loopback name or address is refused (403: a
second guard against DNS rebinding, behind the token); a request without the launch token is
answered 401 before its body is read; bodies over 32 MB are 413; a body over 64 KB is parsed and
validated off the event loop (health answers while a large body is checked); a body is refused
before it is parsed when it holds more than 300,000 values, 100,000 lists and objects or 5,000
strings (no request needs as many), and each coordinate array is read straight into numpy: its
first bad value ends its check. Connections that
have not sent their headers within 5 s are closed, open connections are capped, the open-file limit
is raised to its hard limit at start, and a repeated error is logged once with a count
(`backend.connections`).

Errors: 401 without or with a wrong token; 403 for a Host that is not loopback; 422 for any invalid
request (a missing field, a wrong type, empty or over-long text, joints of the wrong shape, too many
frames or seconds, too many samples, NaN, non-JSON), with `detail` listing each problem found (at
most one per field: a field's check stops at its first bad value), `errors` how many, and `error`
one line naming the fields; 404 for an unknown library or id; 409 for generate / inpaint when the
bundle has no usable t2m stage and for caption when it has no usable m2t stage (missing, damaged, or
a captioner that cannot load: the other stages still serve), and for a library that cannot be read
(naming the file); 413 for bodies over 32 MB; 503 while loading.

Captions: POST /v1/caption {joints: (T, 22, 3) | [(T, 22, 3), ...]} or {features: (T, 263) | [...]},
optional beams (1 = greedy; default the bundle's) and max_new_tokens -> {captions: [one per motion],
beams, max_new_tokens}; at most 16 motions of 5 to 196 frames each (4 to 196 feature frames).

Generation: POST /v1/generate {text, seconds | frames, seed, guidance, iterations, samples, rank,
foot_lock} -> {fps, frames, text, guidance, iterations, foot_lock, match_threshold, samples: [{seed,
joints: [T][22][3], match, fit}]}: "match" is LaMP's text-motion cosine of the sample to the prompt,
below the bundle's calibrated "match_threshold" (null when uncalibrated) the model may not know the
motion ("rank": true puts the samples best first by it); POST /v1/inpaint adds {joints, keep: [[start,
end], ...]}: frame ranges [start, end) of the input to keep, within its first T - 1 frames (T joint
frames are T - 1 motion frames): [[0, T - 1]] continues the input, [[0, a], [b, T - 1]] fills in
between; the kept frames come back exactly as sent. Every motion is fitted onto the bundle's skeleton
(rigid bones; each sample's "fit" says how far that moved its hands and feet, metres) and its planted
feet are locked unless "foot_lock": false.
With "joints_format": "list" (the default) joints are nested lists rounded to 0.01 mm (written as
e.g. -123e-5); with "base64" each sample's joints are the base64 of its little-endian float32
(T, J, 3) bytes, unrounded, with "shape": [T, J, 3] beside them: about a third of the bytes and no
number parsing on the client.

Search: POST /v1/search {library, text | joints, k} -> {hits: [{id, score, caption}], score_threshold,
close_match}: for a text query of a calibrated bundle, close_match is false when the best hit is below
the bundle's calibrated search score ("no close match"); both are null for a search by motion.

Sequences: POST /v1/sequence {segments: [{text, seconds}, ...], seed, guidance, iterations, foot_lock,
joints_format} -> one continuous motion of the segments in order (up to 64 segments, 300 s in all), in
the generate answer's format with "segments": [{text, seconds, start, end}]; POST /v1/sequence/jobs
makes it in the background (202), GET /v1/sequence/jobs/{id} says how many segments are done (and
gives the result when done), DELETE cancels (backend.sequence_service).

Counts: asked for seconds or frames longer than the length estimator's estimate, a /v1/generate prompt
with a count or an end ("jumps twice", "sits down") is made at its estimate and continued in its end
state to the length asked for (backend.held_generation); the answer's "count_hold" {held, reason,
estimated_seconds, requested_seconds, segments} says whether and why (null without a length).

Paths: POST /v1/path {text, points: [[x, z] | [x, y, z], ...], seed, guidance, iterations, foot_lock,
joints_format} -> locomotion along the polyline (Y up, metres; up to 4,096 points and 1,000 m, and
what the prompt covers in 300 s of motion), in the generate answer's format with path_length, speed,
seconds and reached_end; POST /v1/path/jobs, GET and DELETE /v1/path/jobs/{id} as for sequences
(backend.path_service).

Libraries: GET|POST /v1/libraries, DELETE /v1/libraries/{name} (its own copies of motions go with it;
indexed files stay), POST /v1/libraries/{name}/motions (copied into the library; a retried add of
motions the library already holds identically succeeds), GET|DELETE .../motions/{id}, and
POST /v1/libraries/{name}/bvh {folder} (202: indexes a folder of BVH files in the background, every
take captioned and embedded; the folder becomes the library's indexed root, or must lie in it when
the library has one) with GET .../bvh (progress) and DELETE .../bvh (cancel: nothing is written).
"""

from __future__ import annotations

import functools
import json
import os
import re
import secrets
import socket
import sys
import threading
import time
from collections import OrderedDict
from contextlib import contextmanager
from itertools import chain
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Optional, Union

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import (
    BaseModel,
    BeforeValidator,
    Field,
    PlainValidator,
    StrictBool,
    StrictFloat,
    ValidationError,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.text_checks import encoding_problem, text_problem

if TYPE_CHECKING:
    import numpy as np  # imported where used: the service starts before numpy is needed

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
LOOPBACK_HOST_NAMES = ("127.0.0.1", "localhost", "[::1]")  # as a Host header writes them
MAX_TEXT_CHARS = 300
MAX_FRAMES = 196  # 9.8 s at 20 fps
MIN_JOINT_FRAMES = 5  # LaMP's motion encoder needs 4 motion frames: 5 joint frames
MIN_FEATURE_FRAMES = 4
MAX_BODY_BYTES = 32 * 1024 * 1024
# What a body may hold, counted on its bytes before it is parsed (strings count the characters in
# them too): the largest requests, 16 motions of 196 frames, hold 207k numbers in 72k lists
MAX_BODY_VALUES = 300_000  # values (commas)
MAX_BODY_CONTAINERS = 100_000  # lists and objects
MAX_BODY_STRINGS = 5_000  # strings, object keys included (pairs of quotes)
INLINE_BODY_BYTES = 64 * 1024  # bodies up to this are parsed on the event loop (< 2 ms), larger ones off it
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
MAX_ADDED_MOTIONS = 16  # a request; the client sends more in several
MAX_STORED_TEXT_CHARS = 1000  # a caption or tag stored in a library
MAX_OPEN_LIBRARIES = 16  # libraries kept open (each maps its embeddings: one open file)
JOINT_DECIMALS = 5  # 0.01 mm: far below what a rig can show, and half the JSON of full floats
JOINTS_FORMATS = ("list", "base64")
LIBRARY_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$"
PARENT_POLL_SECONDS = 0.25
PARENT_EXIT_GRACE_SECONDS = 1.5  # after the parent's death: then the process exits, whatever runs
SHUTDOWN_GRACE_SECONDS = 2  # SIGTERM: requests in flight get this long, then are cancelled
MAX_COORDINATE = 1e4  # metres (joints) or feature units: far past any motion; keeps float32 and the JSON exact
MAX_REPORTED_ERRORS = 20  # of the problems found, the first 20 are listed


class HostNotAllowed(ValueError):
    """The service binds loopback only: it holds no user accounts and its token travels in clear."""


# -- coordinate arrays ----------------------------------------------------------------------------
# A coordinate field is read straight into numpy: the types of all its numbers are collected by C
# iteration (no Python loop per number), the array made by numpy, its shape and bounds checked by
# numpy. Only when that finds a problem does a Python walk look for the first bad frame to name it
# (and stops there): a field reports one problem, whatever its size.
_NUMBERS = frozenset((float, int))


def _kind(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    return {str: "a string", dict: "an object", list: "a list", int: "a number", float: "a number"}.get(
        type(value), type(value).__name__
    )


def _leaf_types(value: list, depth: int) -> set | None:
    """The types of what sits `depth` lists deep in `value` (None when a level above is not all lists:
    a string there would otherwise be walked character by character)."""
    level = value
    for _ in range(depth - 1):
        if not set(map(type, level)) <= {list}:
            return None
        level = list(chain.from_iterable(level))
    return set(map(type, level))


def _first_problem(frames: list, sizes: tuple) -> str:
    """What is wrong with the first bad frame of `frames`: joints (sizes (22, 3)) or features
    ((None,): every frame as wide as frame 0), found by walking the frames until it (for the error
    message only: the check itself runs in numpy)."""
    joints = sizes != (None,)
    width = None
    for t, frame in enumerate(frames):
        if not isinstance(frame, list):
            return f"frame {t} is {_kind(frame)}, not a list of " + ("joints" if joints else "numbers")
        if joints:
            if len(frame) != sizes[0] or any(not isinstance(p, list) or len(p) != sizes[1] for p in frame):
                bad = next((p for p in frame if not isinstance(p, list)), None)
                if len(frame) == sizes[0] and bad is not None:
                    return f"frame {t} holds {_kind(bad)} where a joint [x, y, z] should be"
                return f"must have shape (T, {sizes[0]}, {sizes[1]}); frame {t} is not {sizes[0]} x {sizes[1]}"
            values = [v for p in frame for v in p]
        else:
            width = len(frame) if width is None else width
            if len(frame) != width or not width:
                return f"must have shape (T, F); frame {t} has {len(frame)} values, frame 0 {width}"
            values = frame
        for value in values:
            if type(value) not in _NUMBERS:
                return f"must be numbers; frame {t} holds {_kind(value)}"
    return "must have shape (T, 22, 3)" if joints else "must have shape (T, F)"


def _clip(value, sizes: tuple, min_frames: int) -> "np.ndarray":
    """One motion: lists (T, *sizes) of numbers -> a float64 array, checked (see above)."""
    import numpy as np

    if not isinstance(value, list):
        raise ValueError(
            f"must be a list of frames of shape (T, {', '.join(str(n or 'F') for n in sizes)}); got {_kind(value)}"
        )
    kinds = _leaf_types(value, len(sizes) + 1)
    if kinds is None or not kinds <= _NUMBERS:
        raise ValueError(_first_problem(value, sizes))
    frames = len(value)
    if frames > MAX_FRAMES:
        raise ValueError(f"at most {MAX_FRAMES} frames ({MAX_FRAMES / 20:.1f} s); got {frames}")
    try:
        array = np.array(value, dtype=np.float64)
    except ValueError:  # ragged
        raise ValueError(_first_problem(value, sizes)) from None
    except OverflowError:  # an integer past any float
        raise ValueError(f"values must be within ±{MAX_COORDINATE:g}; one is far beyond") from None
    if frames and (
        array.ndim != len(sizes) + 1
        or array.shape[-1] == 0
        or any(n is not None and array.shape[i + 1] != n for i, n in enumerate(sizes))
    ):
        raise ValueError(_first_problem(value, sizes))
    if frames < min_frames:
        motion = f" ({min_frames - 1} motion frames for LaMP's encoder)" if sizes != (None,) else ""
        raise ValueError(f"needs at least {min_frames} frames{motion}; got {frames}")
    within = np.abs(array) <= MAX_COORDINATE  # also False for NaN (json.loads reads NaN and Infinity)
    if not within.all():
        t = int(np.flatnonzero(~within.reshape(len(array), -1).all(axis=1))[0])
        if not np.isfinite(array[t]).all():
            raise ValueError(f"must be finite; frame {t} holds NaN or inf")
        unit = " m" if sizes != (None,) else ""
        raise ValueError(f"values must be within ±{MAX_COORDINATE:g}{unit}; frame {t} holds one beyond")
    return array


def _depth(value) -> int:
    """How deep the first number sits (or the first empty list ends): a clip of joints is 3."""
    depth, first = 0, value
    while isinstance(first, list) and first:
        first, depth = first[0], depth + 1
    return depth


def _clips(value, sizes: tuple, min_frames: int) -> list:
    """One motion or a list of up to 16 -> a list of float64 arrays (told apart by their depth)."""
    clip_depth = len(sizes) + 1
    if not isinstance(value, list):
        raise ValueError(f"must be a motion (a list of frames) or a list of motions; got {_kind(value)}")
    clips = value if _depth(value) == clip_depth + 1 else [value]
    if not 1 <= len(clips) <= MAX_CAPTION_MOTIONS:
        raise ValueError(f"give 1 to {MAX_CAPTION_MOTIONS} motions; got {len(clips)}")
    arrays = []
    for i, clip in enumerate(clips):
        try:
            arrays.append(_clip(clip, sizes, min_frames))
        except ValueError as error:
            raise ValueError(f"motion {i}: {error}" if len(clips) > 1 else str(error)) from None
    return arrays


def _number_schema() -> dict:
    return {"type": "number", "minimum": -MAX_COORDINATE, "maximum": MAX_COORDINATE}


def _joints_schema(min_frames: int) -> dict:
    point = {"type": "array", "items": _number_schema(), "minItems": 3, "maxItems": 3}
    frame = {"type": "array", "items": point, "minItems": 22, "maxItems": 22}
    return {"type": "array", "items": frame, "minItems": min_frames, "maxItems": MAX_FRAMES}


def _features_schema() -> dict:
    row = {"type": "array", "items": _number_schema(), "minItems": 1}
    return {"type": "array", "items": row, "minItems": MIN_FEATURE_FRAMES, "maxItems": MAX_FRAMES}


def _one_or_many(clip: dict) -> dict:
    return {"oneOf": [clip, {"type": "array", "items": clip, "minItems": 1, "maxItems": MAX_CAPTION_MOTIONS}]}


def _joints_type(min_frames: int, description: str):
    """A (T, 22, 3) joints field: validated into a float64 array, documented as nested arrays."""
    return Annotated[
        Any,
        PlainValidator(lambda v: _clip(v, (22, 3), min_frames)),
        WithJsonSchema({**_joints_schema(min_frames), "description": description}),
    ]


MotionJoints = _joints_type(
    MIN_JOINT_FRAMES,
    f"global joint positions (T, 22, 3), Y-up, metres, {MIN_JOINT_FRAMES} <= T <= {MAX_FRAMES}, "
    f"each within ±{MAX_COORDINATE:g} m",
)
InpaintJoints = _joints_type(
    MIN_JOINT_FRAMES, f"the input motion: global joint positions (T, 22, 3), {MIN_JOINT_FRAMES} <= T <= {MAX_FRAMES}"
)
CaptionJoints = Annotated[
    Any,
    PlainValidator(lambda v: _clips(v, (22, 3), MIN_JOINT_FRAMES)),
    WithJsonSchema(
        {
            **_one_or_many(_joints_schema(MIN_JOINT_FRAMES)),
            "description": f"one motion (T, 22, 3) of global joint positions (Y-up, metres, {MIN_JOINT_FRAMES} <= T <= "
            f"{MAX_FRAMES}) or a list of up to {MAX_CAPTION_MOTIONS}",
        }
    ),
]
CaptionFeatures = Annotated[
    Any,
    PlainValidator(lambda v: _clips(v, (None,), MIN_FEATURE_FRAMES)),
    WithJsonSchema(
        {
            **_one_or_many(_features_schema()),
            "description": f"one motion (T, F) of HumanML3D features (denormalised, {MIN_FEATURE_FRAMES} <= T <= "
            f"{MAX_FRAMES}, F the bundle's: 263 for t2m; every frame as wide) or a list of up to "
            f"{MAX_CAPTION_MOTIONS}",
        }
    ),
]


# -- request bodies -------------------------------------------------------------------------------
def _check_text(value: str) -> str:
    if len(value) > MAX_TEXT_CHARS:  # first: the character checks walk the text
        raise ValueError(f"at most {MAX_TEXT_CHARS} characters; got {len(value)}")
    problem = text_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return value


# What text_problem accepts, as a JSON Schema pattern: no control character but tab and line breaks
# (and no lone surrogate, which JSON Schema cannot name), and at least one character that str.strip()
# keeps (whitespace as Python counts it, spelled out: ECMA's \s differs).
_CONTROLS = "\\x00-\\x08\\x0b\\x0c\\x0e-\\x1f\\x7f-\\x9f"
STORED_TEXT_PATTERN = f"^[^{_CONTROLS}]*$"
TEXT_PATTERN = (
    f"^[^{_CONTROLS}]*[^\\x00-\\x20\\x7f-\\xa0\\u1680\\u2000-\\u200a\\u2028\\u2029\\u202f\\u205f"
    f"\\u3000][^{_CONTROLS}]*$"
)
TEXT_SCHEMA = {"minLength": 1, "maxLength": MAX_TEXT_CHARS, "pattern": TEXT_PATTERN}


def _json_integer(value):
    """JSON Schema's integers include 94.0 (a number whose fraction is zero): taken as 94. A boolean
    or a string stays what it is, for the strict check to refuse."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**63:
        return int(value)
    return value


def _bounded(**constraints):
    """A strict JSON integer with bounds (inside the type, so that an optional one documents them)."""
    return Annotated[int, Field(strict=True, **constraints), BeforeValidator(_json_integer)]


def _absent_by_default(schema: dict) -> None:
    """An optional field that takes no null: the document shows no default (absent is absent)."""
    schema.pop("default", None)


def _text_schema(schema: dict) -> None:
    _absent_by_default(schema)
    schema.update(TEXT_SCHEMA)


class MotionQuery(BaseModel):
    model_config = {
        "extra": "forbid",
        "json_schema_extra": {"oneOf": [{"required": ["text"]}, {"required": ["joints"]}]},
    }

    text: str = Field(
        None,
        description=f"1 to {MAX_TEXT_CHARS} characters, not only spaces, no control "
        "characters but tabs and line breaks; exactly one of text and joints",
        json_schema_extra=_text_schema,
    )
    joints: MotionJoints = Field(None, json_schema_extra=_absent_by_default)

    @field_validator("text")
    @classmethod
    def _text(cls, value):
        return _check_text(value)

    @model_validator(mode="after")
    def _one_of(self):
        if (self.text is None) == (self.joints is None):
            raise ValueError("give exactly one of 'text' or 'joints'")
        return self


class GenerateRequest(BaseModel):
    model_config = {
        "extra": "forbid",
        "json_schema_extra": {
            "not": {
                "required": ["seconds", "frames"],
                "properties": {"seconds": {"type": "number"}, "frames": {"type": "integer"}},
            }
        },
    }

    text: str = Field(
        ...,
        description=f"the prompt, 1 to {MAX_TEXT_CHARS} characters (not only spaces, no control "
        "characters but tabs and line breaks)",
        json_schema_extra=TEXT_SCHEMA,
    )
    seconds: Optional[float] = Field(
        None,
        gt=0,
        le=MAX_SECONDS,
        allow_inf_nan=False,
        strict=True,
        description=f"length in seconds (rounded to 4 frames), at most {MAX_SECONDS:g}; "
        "at most one of seconds and frames (default: the length "
        "estimator's). /v1/generate holds a prompt's count or end when "
        "this is longer than its estimate (the answer's count_hold)",
    )
    frames: Optional[_bounded(ge=4, le=MAX_FRAMES, multiple_of=4)] = Field(
        None, description=f"length in frames: a multiple of 4, at most {MAX_FRAMES}"
    )
    seed: _bounded(ge=0, le=MAX_SEED) = Field(0, description="sample i uses seed + i")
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
    samples: _bounded(ge=1, le=MAX_SAMPLES) = Field(1, description=f"motions to generate, at most {MAX_SAMPLES}")
    rank: StrictBool = Field(
        False, description="order the samples best first by LaMP's match to the text (each sample's 'match' cosine)"
    )
    foot_lock: StrictBool = Field(
        True,
        description="pin planted feet where they landed (the generated feet slide); the "
        "motion is fitted onto the bundle's skeleton either way",
    )
    joints_format: Literal["list", "base64"] = Field(
        "list",
        description='how the response carries each sample\'s joints: "list" = nested [T][J][3] numbers '
        'rounded to 0.01 mm; "base64" = base64 of little-endian float32 (T, J, 3) bytes '
        '(unrounded) with the sample\'s "shape"',
    )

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


KEEP_RANGE = Annotated[
    list[_bounded()],
    Field(
        min_length=2,
        max_length=2,
        json_schema_extra={"items": {"type": "integer", "minimum": 0, "maximum": MAX_FRAMES - 1}},
    ),
]


class InpaintRequest(GenerateRequest):
    joints: InpaintJoints = Field(...)
    keep: list[KEEP_RANGE] = Field(
        ...,
        min_length=1,
        max_length=MAX_KEEP_RANGES,
        description="frame ranges [start, end) of the input to keep, within its first T - 1 frames (T joint frames "
        "are T - 1 motion frames; an end of T is refused): [[0, T - 1]] continues the input, "
        "[[0, a], [b, T - 1]] fills in between; together they must cover at least one whole 4-frame "
        "token ([0, 4], [4, 8], ...)",
    )
    align: StrictBool = Field(True, description="place the output so that its kept frames sit on the input's")

    @field_validator("keep")
    @classmethod
    def _keep(cls, value):
        for i, pair in enumerate(value):
            if not 0 <= pair[0] < pair[1] <= MAX_FRAMES - 1:
                raise ValueError(
                    f"range {i} must be [start, end] with 0 <= start < end <= {MAX_FRAMES - 1} "
                    f"(T - 1 for an input of T frames); got {pair}"
                )
        return value


class CaptionRequest(BaseModel):
    model_config = {
        "extra": "forbid",
        "json_schema_extra": {"oneOf": [{"required": ["joints"]}, {"required": ["features"]}]},
    }

    joints: CaptionJoints = Field(None, json_schema_extra=_absent_by_default)
    features: CaptionFeatures = Field(None, json_schema_extra=_absent_by_default)
    beams: Optional[_bounded(ge=1, le=MAX_BEAMS)] = Field(
        None,
        description="beam search width, 1 = greedy; default the bundle's. With beams, "
        "LaMP picks among the beams and the bundle's sampled captions",
    )
    max_new_tokens: Optional[_bounded(ge=1, le=MAX_CAPTION_TOKENS)] = Field(
        None, description="caption length limit in tokens; default the bundle's"
    )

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
        ...,
        description="(T, 22, 3) global joint positions, Y-up, metres: nested lists, or with joints_format "
        '"base64" the base64 of their little-endian float32 bytes (C order)',
    )
    shape: Optional[list[int]] = Field(None, description='with joints_format "base64": [T, J, 3] of the decoded array')
    match: Optional[float] = Field(
        None,
        description="LaMP's text-motion cosine of the sample to the prompt (pooled "
        "embeddings; every generate and inpaint sample has it): below the "
        "response's match_threshold the model may not know the motion",
    )
    fit: Optional[dict[str, float]] = Field(
        None,
        description="how far fitting onto the bundle's skeleton moved the generated frames' wrists (hand_median, "
        "hand_p95) and ankles and toes (foot_median, foot_p95), metres, and the fraction of limb "
        "frames whose wrist or ankle was out of reach (unreachable_fraction)",
    )


class HeldSpan(BaseModel):
    text: str = Field(..., description="the prompt, or the end state it continues in")
    seconds: float
    start: int = Field(..., description="its first frame in each sample")
    end: int = Field(..., description="one past its last frame")


class CountHold(BaseModel):
    held: bool = Field(
        ...,
        description="true: the prompt (it has a count or an end, and the length asked for is "
        "longer than the length estimator's estimate for it) was made at its "
        "estimate, then continued in its end state to the length asked for; false: "
        "made as asked",
    )
    reason: str = Field(
        ...,
        description="why, in words (e.g. \"count: 2.6 s as estimated, then 'a person stands "
        "still'\" or 'no count or end: the prompt fills the time')",
    )
    estimated_seconds: Optional[float] = Field(
        ..., description="the length estimator's length for the prompt (null: the bundle has none)"
    )
    requested_seconds: float = Field(..., description="the length asked for, in whole 4-frame tokens")
    segments: list[HeldSpan] = Field(..., description="the parts of each sample: one, or the prompt and its end state")


class GenerateResponse(BaseModel):
    fps: float
    frames: int
    text: str
    guidance: float
    iterations: int
    foot_lock: bool = Field(True, description="whether planted feet were locked")
    joints_format: Literal["list", "base64"] = "list"
    match_threshold: Optional[float] = Field(
        ...,
        description="the bundle's calibrated match threshold (python -m "
        "training calibrate): a sample whose match is below "
        "it shows a motion the model may not know; null when "
        "the bundle is not calibrated",
    )
    samples: list[GeneratedSample]
    count_hold: Optional[CountHold] = Field(
        None,
        description="/v1/generate asked for a length: whether the prompt's "
        "count was held (null without a length, and for "
        "in-painting)",
    )


class SearchRequest(MotionQuery):
    library: str = Field(..., pattern=LIBRARY_NAME, description="a library name (a folder under --library-root)")
    k: _bounded(ge=1, le=MAX_K) = Field(5)


def _check_texts(values: list) -> list:
    for i, value in enumerate(values):  # stored as given (an empty caption included), so it must encode
        if len(value) > MAX_STORED_TEXT_CHARS:
            raise ValueError(f"item {i} has {len(value)} characters; at most {MAX_STORED_TEXT_CHARS}")
        problem = encoding_problem(value)
        if problem is not None:
            raise ValueError(f"item {i} {problem}")
    return values


class NewMotion(BaseModel):
    model_config = {"extra": "forbid"}

    id: str = Field(..., pattern=LIBRARY_NAME)
    joints: MotionJoints = Field(...)
    captions: list[str] = Field(
        default_factory=list,
        max_length=16,
        description=f"each at most {MAX_STORED_TEXT_CHARS} characters",
        json_schema_extra={
            "items": {"type": "string", "maxLength": MAX_STORED_TEXT_CHARS, "pattern": STORED_TEXT_PATTERN}
        },
    )
    tags: list[str] = Field(
        default_factory=list,
        max_length=32,
        description=f"each at most {MAX_STORED_TEXT_CHARS} characters",
        json_schema_extra={
            "items": {"type": "string", "maxLength": MAX_STORED_TEXT_CHARS, "pattern": STORED_TEXT_PATTERN}
        },
    )

    @field_validator("captions", "tags")
    @classmethod
    def _texts(cls, values):
        return _check_texts(values)


class AddRequest(BaseModel):
    model_config = {"extra": "forbid"}

    motions: list[NewMotion] = Field(
        ...,
        min_length=1,
        max_length=MAX_ADDED_MOTIONS,
        description="ids must differ; an id the library holds is refused (409) unless "
        "it holds exactly this motion, captions and tags (a retried add)",
    )


class CreateRequest(BaseModel):
    model_config = {"extra": "forbid"}

    name: str = Field(..., pattern=LIBRARY_NAME)


class BvhFolderRequest(BaseModel):
    model_config = {"extra": "forbid"}

    folder: str = Field(
        ...,
        min_length=1,
        max_length=4096,
        json_schema_extra={"pattern": STORED_TEXT_PATTERN},
        description="absolute path of a folder of .bvh files on this machine (searched recursively): "
        "it becomes the library's indexed root, or must lie inside the root of a "
        "library that has one",
    )
    replace: StrictBool = Field(
        False,
        description="rebuild the library from this folder alone (default: add the "
        "takes it does not hold yet, creating the library if needed)",
    )

    @field_validator("folder")
    @classmethod
    def _folder(cls, value):
        problem = encoding_problem(value)
        if problem is not None:
            raise ValueError(problem)
        if not os.path.isabs(value):
            raise ValueError(f"must be an absolute path; got {value!r}")
        return value


class Hit(BaseModel):
    id: str
    score: float = Field(..., description="cosine of the query's LaMP embedding with the motion's pooled embedding")
    caption: str


class SearchResponse(BaseModel):
    hits: list[Hit]
    score_threshold: Optional[float] = Field(
        None,
        description="for a text query: the bundle's calibrated search "
        "score; when the best hit is below it the library "
        "holds no close match. null for a search by motion "
        "or an uncalibrated bundle",
    )
    close_match: Optional[bool] = Field(
        None, description="whether the best hit reaches score_threshold (null where there is no threshold)"
    )


class EmbedResponse(BaseModel):
    kind: str  # "text": (D,) ; "motion": (Q, D) per-query
    embedding: list


class Problem(BaseModel):
    detail: str
    error: Optional[str] = None


class FieldProblem(BaseModel):
    loc: list[Union[str, int]]
    msg: str
    type: str


class ValidationProblem(BaseModel):
    detail: list[FieldProblem] = Field(
        ...,
        description="the problems found (the first 20): at most one per field, "
        "each field's check stopping at its first bad value",
    )
    error: str = Field(..., description="one line: 'field: problem; ...'")
    errors: int = Field(..., description="how many problems were found")


class IndexJob(BaseModel):
    name: str
    folder: str
    status: Literal["running", "done", "failed", "cancelled"]
    stage: str = Field(..., description="reading, captioning or embedding; done once finished")
    done: int
    total: int
    count: Optional[int] = Field(None, description="when done: the library's motions")
    added: Optional[int] = Field(None, description="when done: the motions this folder added")
    error: Optional[str] = None


BODY_MODELS = (
    MotionQuery,
    GenerateRequest,
    InpaintRequest,
    CaptionRequest,
    SearchRequest,
    AddRequest,
    CreateRequest,
    BvhFolderRequest,
    ValidationProblem,
    Problem,
)


# -- the application ------------------------------------------------------------------------------
class IndexingJob:
    """A BVH folder being indexed into a library on its own thread (POST /v1/libraries/{name}/bvh)."""

    def __init__(self, name: str, folder: str):
        self.name, self.folder = name, folder
        self.status, self.stage, self.done, self.total = "running", "reading", 0, 0
        self.count: int | None = None
        self.added: int | None = None
        self.error: str | None = None
        self.cancel = threading.Event()
        self.thread: threading.Thread | None = None

    def progress(self, done: int, total: int, stage: str) -> None:
        from backend.library import IndexingCancelled

        if self.cancel.is_set():
            raise IndexingCancelled()
        self.done, self.total, self.stage = done, total, stage

    def state(self) -> dict:
        return IndexJob(
            name=self.name,
            folder=self.folder,
            status=self.status,
            stage=self.stage,
            done=self.done,
            total=self.total,
            count=self.count,
            added=self.added,
            error=self.error,
        ).model_dump()


class ServiceState:
    """The engine (loaded in the background), the opened libraries (the most recently used
    MAX_OPEN_LIBRARIES of them: each keeps its embeddings' file mapped) and the indexing jobs."""

    def __init__(
        self,
        bundle: str | None,
        library_root: str | None,
        batching: bool = True,
        precision: str = "fp32",
        max_open_libraries: int = MAX_OPEN_LIBRARIES,
    ):
        self.bundle_arg = bundle
        self.batching = batching
        self.precision = precision
        self.library_root = Path(library_root) if library_root else None
        self.engine = None
        self.status = "loading"
        self.error: str | None = None
        self.max_open_libraries = max_open_libraries
        self._libraries: OrderedDict[str, tuple[int, object]] = OrderedDict()
        self._jobs: dict[str, IndexingJob] = {}
        self._lock = threading.Lock()  # library writes and the cache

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

    def library_path(self, name: str) -> Path:
        if self.library_root is None:
            raise HTTPException(404, detail="library: this service was started without --library-root")
        if not re.match(LIBRARY_NAME, name):
            raise HTTPException(404, detail=f"library: no library named {name!r}")
        return self.library_root / name

    def library(self, name: str):
        from backend.library import MANIFEST, LibraryError, open_library

        engine = self.ready_engine()
        path = self.library_path(name)
        try:
            stamp = (path / MANIFEST).stat().st_mtime_ns if (path / MANIFEST).is_file() else None
        except OSError:
            stamp = None
        if stamp is None:
            raise HTTPException(404, detail=f"library: no library named {name!r}")
        with self._lock:
            cached = self._libraries.get(name)
            if cached is None or cached[0] != stamp:
                try:
                    library = open_library(path, engine)
                    cached = ((path / MANIFEST).stat().st_mtime_ns, library)
                except (LibraryError, OSError) as error:
                    self._libraries.pop(name, None)
                    raise HTTPException(409, detail=f"library: {error}") from None
                self._libraries[name] = cached
            self._libraries.move_to_end(name)
            while len(self._libraries) > self.max_open_libraries:
                # the least recently used goes; its map closes with the last request still using it
                self._libraries.popitem(last=False)
            return cached[1]

    def forget(self, name: str) -> None:
        with self._lock:
            self._libraries.pop(name, None)

    @property
    def open_libraries(self) -> list[str]:
        return list(self._libraries)

    def library_names(self) -> list[str]:
        from backend.library import MANIFEST

        if self.library_root is None or not self.library_root.is_dir():
            return []
        return sorted(
            p.name for p in self.library_root.iterdir() if re.match(LIBRARY_NAME, p.name) and (p / MANIFEST).is_file()
        )

    # -- indexing folders of BVH files ----------------------------------------------------------
    def job(self, name: str) -> IndexingJob | None:
        return self._jobs.get(name)

    def start_indexing(self, name: str, folder: str, replace: bool) -> IndexingJob:
        """Index `folder` into library `name` on a thread of its own: the request that asks for it
        and every other one are answered meanwhile (the engine interleaves them with its batches)."""
        from backend.library import MANIFEST

        engine = self.ready_engine()
        path = self.library_path(name)
        with self._lock:
            running = self._jobs.get(name)
            if running is not None and running.status == "running":
                raise HTTPException(409, detail=f"library: {name!r} is already indexing {running.folder}")
            if not Path(folder).is_dir():
                raise RequestValidationError(
                    [{"loc": ("body", "folder"), "msg": f"{folder} is not a folder", "type": "value_error"}]
                )
            mode = "replace" if replace else ("add" if (path / MANIFEST).is_file() else "create")
            job = IndexingJob(name, folder)
            self._jobs[name] = job
        job.thread = threading.Thread(
            target=self._index, args=(job, engine, path, mode), name=f"index-{name}", daemon=True
        )
        job.thread.start()
        return job

    def _index(self, job: IndexingJob, engine, path: Path, mode: str) -> None:
        from backend.library import IndexingCancelled, LibraryError, index_bvh_folder

        try:
            before = 0
            if mode == "add":
                before = len(self.library(job.name))
            library = index_bvh_folder(job.folder, path, engine, mode=mode, progress=job.progress)
            job.count, job.added = len(library), len(library) - before
            job.stage, job.status = "done", "done"
        except IndexingCancelled:
            job.status = "cancelled"
        except (LibraryError, ValueError, OSError) as error:
            job.error, job.status = str(error), "failed"
        except HTTPException as error:
            job.error, job.status = str(error.detail), "failed"
        except Exception as error:  # reported through the job: the service stays up
            job.error, job.status = f"{type(error).__name__}: {error}", "failed"
        finally:
            self.forget(job.name)


def _location(error: dict) -> str:
    # loc is ("body", field, ...); JSON errors give a character offset instead of a field
    return ".".join(str(x) for x in error.get("loc", ())[1:] if isinstance(x, str)) or "body"


def _without_field_name(location: str, message: str) -> str:
    """A message that starts by naming its own field ("keep[0] must ...", "joints must ...") says it
    once: the location already names it."""
    field = location.rsplit(".", 1)[-1]
    for prefix in (f"{field}: ", f"{field} "):
        if message.startswith(prefix):
            return message[len(prefix) :]
    return (
        re.sub(rf"^{re.escape(field)}\[(\d+)\]", r"range \1", message)
        if field == "keep"
        else re.sub(rf"^{re.escape(field)}\[(\d+)\]", r"item \1", message)
    )


def _one_line(errors: list[dict]) -> str:
    return "; ".join(f"{_location(error)}: {error.get('msg', 'invalid')}" for error in errors)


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


async def _answer(send, status: int, body: dict, headers: tuple = ()) -> None:
    data = json.dumps(body).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": data})


def host_is_loopback(value: bytes | None) -> bool:
    """Whether a Host header names this machine's loopback (127.0.0.1, localhost, [::1], any port).
    A request without one (HTTP/1.0) passes: browsers, whose pages DNS rebinding turns against
    local services, always send it."""
    if value is None:
        return True
    host = value.decode("latin-1").strip().lower()
    if host.startswith("["):
        name, _, port = host.partition("]")
        name, port = name + "]", port[1:] if port.startswith(":") else port
    else:
        name, _, port = host.partition(":")
    return name in LOOPBACK_HOST_NAMES and (port == "" or (port.isdigit() and len(port) <= 5))


class LoopbackHostOnly:
    """ASGI middleware, outermost: 403 for a request whose Host header is not a loopback name or
    address (a page served from a rebound domain name sends that name)."""

    def __init__(self, app, drain_limit: int):
        self.app, self.drain_limit = app, drain_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        hosts = [value for name, value in scope.get("headers") or [] if name == b"host"]
        if len(hosts) <= 1 and host_is_loopback(hosts[0] if hosts else None):
            return await self.app(scope, receive, send)
        await _drain(receive, self.drain_limit)
        message = "host: the service answers only requests for 127.0.0.1, localhost or [::1]"
        await _answer(send, 403, {"detail": message, "error": message})


class TokenRequired:
    """ASGI middleware: a request without the launch token is answered 401 before its body is read
    or parsed, so neither a 413 nor a 422 tells an unauthorised caller anything."""

    def __init__(self, app, token: str, drain_limit: int):
        self.app, self.token, self.drain_limit = app, token, drain_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = _bearer_token(scope)
        if given is not None and token_matches(given, self.token):
            return await self.app(scope, receive, send)
        await _drain(receive, self.drain_limit)
        await _answer(send, 401, {"detail": UNAUTHORISED, "error": UNAUTHORISED}, ((b"www-authenticate", b"Bearer"),))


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
        await _answer(
            send,
            413,
            {"detail": f"body: larger than the limit of {self.limit // (1024 * 1024)} MB", "error": "body: too large"},
        )


# -- reading bodies -------------------------------------------------------------------------------
def _body_error(message: str, kind: str = "value_error") -> RequestValidationError:
    return RequestValidationError([{"loc": ("body",), "msg": message, "type": kind}])


def parse_body(model: type[BaseModel], raw: bytes) -> BaseModel:
    """A request body -> the validated `model` (run on a worker thread: the event loop keeps
    answering). Refused before parsing when it holds more values, lists or objects than any request
    needs: the JSON parser would make a Python object of each."""
    values = raw.count(b",") + 1
    if values > MAX_BODY_VALUES:
        raise _body_error(f"holds about {values:,} values; a request holds at most {MAX_BODY_VALUES:,}")
    containers = raw.count(b"[") + raw.count(b"{")
    if containers > MAX_BODY_CONTAINERS:
        raise _body_error(
            f"holds about {containers:,} lists and objects; a request holds at most {MAX_BODY_CONTAINERS:,}"
        )
    strings = raw.count(b'"') // 2
    if strings > MAX_BODY_STRINGS:
        raise _body_error(
            f"holds about {strings:,} strings and field names; a request holds at most {MAX_BODY_STRINGS:,}"
        )
    if not raw.strip():
        raise _body_error("a JSON object is required", "missing")
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise _body_error(f"not valid JSON (not UTF-8: byte {error.start})", "json_invalid") from None
    except json.JSONDecodeError as error:
        raise _body_error(f"not valid JSON ({error.msg} at character {error.pos})", "json_invalid") from None
    except (ValueError, RecursionError) as error:  # e.g. an integer of more than 4,300 digits; deep nesting
        raise _body_error(f"not valid JSON ({type(error).__name__}: {str(error)[:100]})", "json_invalid") from None
    unknown: list[tuple] = []
    _unknown_fields(model, data, ("body",), unknown)
    if unknown:  # (pydantic would list each one, however many)
        raise RequestValidationError(
            [{"loc": loc, "msg": "Extra inputs are not permitted", "type": "extra_forbidden"} for loc in unknown]
        )
    try:
        return model.model_validate(data)
    except ValidationError as error:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in error.errors()]) from None


def _unknown_fields(model: type[BaseModel], data, loc: tuple, found: list) -> None:
    """The fields of `data` (and of the objects nested in it that are models) that `model` does not
    have, by set arithmetic on the keys: the count is exact, the locations listed are the first 20."""
    import typing

    if not isinstance(data, dict):
        return
    extra = len(data.keys() - model.model_fields.keys())
    if extra:
        listed = [key for key in data if key not in model.model_fields][:MAX_REPORTED_ERRORS]
        found.extend((*loc, key) for key in listed)
        found.extend([()] * (extra - len(listed)))  # counted, not listed
    for name, info in model.model_fields.items():
        value, kind = data.get(name), info.annotation
        if typing.get_origin(kind) is list and isinstance(value, list) and len(value) <= MAX_ADDED_MOTIONS:
            inner = typing.get_args(kind)[0]
            if isinstance(inner, type) and issubclass(inner, BaseModel):
                for index, item in enumerate(value):
                    _unknown_fields(inner, item, (*loc, name, index), found)


def _body(model: type[BaseModel]):
    """A route parameter: the request's body as `model`, parsed and validated off the event loop."""

    async def read(request: Request):
        raw = await request.body()
        if len(raw) <= INLINE_BODY_BYTES:  # a few milliseconds at most: not worth a thread hop
            return parse_body(model, raw)
        return await run_in_threadpool(parse_body, model, raw)

    read.__name__ = f"read_{model.__name__}"
    return Depends(read)


def _documented_body(model: type[BaseModel]) -> dict:
    """`openapi_extra` of a route whose body `_body` reads: the request body the document shows."""
    return {
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}},
        }
    }


@contextmanager
def _motion_errors_as_422(field: str = "joints"):
    """Motions that pass the schema but not the motion math (e.g. too short to encode) are the
    client's error: 422 on the joints field, like every other validation failure."""
    try:
        yield
    except ValueError as error:
        raise RequestValidationError([{"loc": ("body", field), "msg": str(error), "type": "value_error"}]) from None


@contextmanager
def _library_errors(what: str = "library"):
    """A library that cannot be read (a damaged or missing file, a source outside its root) is a 409
    naming the file."""
    from backend.library import LibraryError

    try:
        yield
    except LibraryError as error:
        raise HTTPException(409, detail=f"{what}: {error}") from None


@contextmanager
def _generation_errors(field: str = "body"):
    """The bundle without a usable t2m stage is a 409; a request the models cannot serve (a length
    the length estimator must guess but cannot, kept ranges past the input) a 422 on its field."""
    from backend.engine import StageMissingError

    try:
        yield
    except StageMissingError as error:
        raise HTTPException(409, detail=f"t2m: {error}") from None
    except ValueError as error:
        message = str(error)
        named = message.split(maxsplit=1)[0].rstrip(":").split("[", 1)[0] if message else ""
        location = (
            named if named in ("text", "seconds", "frames", "keep", "joints", "guidance", "iterations") else field
        )
        raise RequestValidationError([{"loc": ("body", location), "msg": message, "type": "value_error"}]) from None


@contextmanager
def _caption_errors(field: str):
    """No usable m2t stage (missing, damaged, or a captioner that cannot load) is a 409; a motion
    the models cannot take (too short, features of the wrong width) a 422 on its field."""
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


@functools.lru_cache(maxsize=64)
def _joints_template(frames: int, joints: int) -> str:
    """The printf template of the JSON text of (frames, joints, 3) numbers in units of 1e-5 m."""
    point = f"[%de-{JOINT_DECIMALS},%de-{JOINT_DECIMALS},%de-{JOINT_DECIMALS}]"
    frame = "[" + ",".join([point] * joints) + "]"
    return "[" + ",".join([frame] * frames) + "]"


def joints_json(joints) -> str:
    """(T, J, 3) joints -> the JSON text of [T][J][3] numbers in metres, rounded to 0.01 mm.

    Written as integers in units of 1e-5 with an exponent ("-123e-5", valid JSON numbers), all of
    them by one printf-style format of a cached template: no Python loop over the numbers (float
    repr, or formatting point by point, would cost more than the rest of the HTTP exchange)."""
    import numpy as np

    units = np.round(np.asarray(joints, dtype=np.float64) * 10**JOINT_DECIMALS).astype(np.int64)
    units = units.reshape(len(units), -1, 3)
    frames, count = units.shape[0], units.shape[1]
    if frames <= MAX_FRAMES:
        return _joints_template(frames, count) % tuple(units.ravel().tolist())
    # Sequences and paths run to thousands of frames: a cached template of that size would be
    # megabytes per length, so long motions are written a frame at a time from the one-frame template.
    frame = _joints_template(1, count)[1:-1]
    return "[" + ",".join(frame % tuple(row) for row in units.reshape(frames, -1).tolist()) + "]"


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


def _generation_response(engine, generation, joints_format: str = "list", count_hold: dict | None = None) -> Response:
    if joints_format not in JOINTS_FORMATS:
        raise ValueError(f"joints_format must be one of {JOINTS_FORMATS}; got {joints_format!r}")
    head = json.dumps(
        {
            "fps": engine.bundle.fps,
            "frames": generation.frames,
            "text": generation.text,
            "guidance": generation.guidance,
            "iterations": generation.iterations,
            "foot_lock": generation.foot_lock,
            "joints_format": joints_format,
            "match_threshold": engine.calibration.match_threshold,
            **({"count_hold": count_hold} if count_hold is not None else {}),
        }
    )
    samples = ",".join(_sample_json(s, joints_format) for s in generation.samples)
    return Response(content=head[:-1] + f',"samples":[{samples}]}}', media_type="application/json")


def _problem(description: str) -> dict:
    return {"description": description, "model": Problem}


# Every operation: the token and the Host header are checked first.
COMMON_RESPONSES = {401: _problem("missing or wrong token"), 403: _problem("the Host header is not a loopback name")}
BODY_RESPONSES = {
    413: _problem("body over 32 MB"),
    422: {"description": "invalid request: the problems found, at most one per field", "model": ValidationProblem},
}
LOADING = {503: _problem("models loading")}
UNKNOWN_LIBRARY = {404: _problem("unknown library")}
UNREADABLE_LIBRARY = {409: _problem("the library cannot be read (names the file)")}
GENERATION_RESPONSES = {**BODY_RESPONSES, **LOADING, 409: _problem("the bundle has no usable t2m stage")}
LIBRARY_NAME_PARAM = Annotated[str, PathParam(pattern=LIBRARY_NAME, description="a library name")]
ITEM_ID_PARAM = Annotated[str, PathParam(pattern=LIBRARY_NAME, description="a motion id")]


def create_app(state: ServiceState, token: str) -> FastAPI:
    from backend.path_service import BODY_MODELS as PATH_BODY_MODELS
    from backend.path_service import add_path_routes
    from backend.sequence_service import BODY_MODELS as SEQUENCE_BODY_MODELS
    from backend.sequence_service import add_sequence_routes

    # FastAPI's schema and docs pages would answer without the token: off, and the schema is served
    # at /v1/openapi.json behind it like every other route.
    app = FastAPI(
        title="LaMP backend",
        version="1",
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        responses=COMMON_RESPONSES,
        description="Local service for the LaMP Blender extension. Every endpoint needs "
        "`Authorization: Bearer <token>` (printed at launch) and a loopback Host. "
        "Invalid requests get 422, listing the problems found: at most one per "
        "field, whose check stops at its first bad value.",
    )
    bearer = HTTPBearer(auto_error=False)

    async def authorised(credentials: Optional[HTTPAuthorizationCredentials] = Depends(bearer)) -> None:
        # (TokenRequired has already refused requests without the token; this documents the scheme
        # in the OpenAPI schema and guards an app mounted without the middleware)
        if credentials is None or not token_matches(credentials.credentials, token):
            raise HTTPException(401, detail=UNAUTHORISED, headers={"WWW-Authenticate": "Bearer"})

    guarded = [Depends(authorised)]

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, error: RequestValidationError):
        found = error.errors()
        errors = []
        for e in found[:MAX_REPORTED_ERRORS]:
            entry = {
                "loc": list(e.get("loc", ("body",))),
                "msg": str(e.get("msg", "")).removeprefix("Value error, "),
                "type": str(e.get("type", "value_error")),
            }
            entry["msg"] = _without_field_name(_location(entry), entry["msg"])
            errors.append(entry)
        line = _one_line(errors)
        if len(found) > MAX_REPORTED_ERRORS:
            line += f"; and {len(found) - MAX_REPORTED_ERRORS} more"
        return JSONResponse(status_code=422, content={"detail": errors, "error": line, "errors": len(found)})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        if error.status_code == 400:
            # FastAPI's own 400 for a body it cannot even decode: answer it like every other invalid
            # body, a 422 naming the body.
            errors = [{"loc": ["body"], "msg": f"not valid JSON ({error.detail})", "type": "json_invalid"}]
            return JSONResponse(status_code=422, content={"detail": errors, "error": _one_line(errors), "errors": 1})
        return await http_exception_handler(request, error)

    def document() -> dict:
        """FastAPI's document, with the request bodies that routes read themselves (`_body`)."""
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi
            from pydantic.json_schema import models_json_schema

            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            _, definitions = models_json_schema(
                [(m, "validation") for m in (*BODY_MODELS, *SEQUENCE_BODY_MODELS, *PATH_BODY_MODELS)],
                ref_template="#/components/schemas/{model}",
            )
            schema.setdefault("components", {}).setdefault("schemas", {}).update(definitions.get("$defs", {}))
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = document

    @app.get("/v1/openapi.json", dependencies=guarded)
    async def openapi() -> dict:
        return app.openapi()

    # async: answered on the event loop, so a long caption or generation holding every worker thread
    # cannot make the service look dead to a client's short health timeout
    @app.get("/v1/health", dependencies=guarded)
    async def health() -> dict:
        body = {"status": state.status, "libraries": state.library_names()}
        if state.engine is not None:
            body["bundle"] = state.engine.info()
        if state.error:
            body["error"] = state.error
        return body

    @app.post(
        "/v1/search",
        response_model=SearchResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(SearchRequest),
        responses={**BODY_RESPONSES, **LOADING, **UNKNOWN_LIBRARY, **UNREADABLE_LIBRARY},
    )
    def search(request: SearchRequest = _body(SearchRequest)) -> SearchResponse:
        library = state.library(request.library)
        engine = state.ready_engine()
        with _motion_errors_as_422(), _library_errors():
            if request.text is not None:
                hits = library.search_text(engine, request.text, k=request.k)
            else:
                hits = library.search_motion(engine, request.joints, k=request.k)
        # the threshold is calibrated on text-to-motion scores; motion-to-motion ones are another scale
        threshold = engine.calibration.search_threshold if request.text is not None else None
        close = None if threshold is None else bool(hits) and hits[0].score >= threshold
        return SearchResponse(
            hits=[Hit(id=h.id, score=h.score, caption=h.caption) for h in hits],
            score_threshold=threshold,
            close_match=close,
        )

    @app.post(
        "/v1/embed",
        response_model=EmbedResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(MotionQuery),
        responses={**BODY_RESPONSES, **LOADING},
    )
    def embed(request: MotionQuery = _body(MotionQuery)) -> EmbedResponse:
        engine = state.ready_engine()
        if request.text is not None:
            return EmbedResponse(kind="text", embedding=engine.embed_text([request.text])[0].tolist())
        with _motion_errors_as_422():
            motion = engine.embed_motion([request.joints])[0]
        return EmbedResponse(kind="motion", embedding=motion.tolist())

    @app.post(
        "/v1/generate",
        response_model=GenerateResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(GenerateRequest),
        responses=GENERATION_RESPONSES,
    )
    def generate(request: GenerateRequest = _body(GenerateRequest)):
        """Motion from text. Asked for a length longer than the length estimator's for a prompt with a count
        or an end ("jumps twice", "sits down"), the prompt is made at its estimate and continued in its end
        state (the model alone would repeat it to fill the time): "count_hold" says whether and why."""
        from backend.held_generation import generate_held

        engine = state.ready_engine()
        with _generation_errors("seconds"):
            held = generate_held(
                engine,
                request.text,
                seconds=request.seconds,
                frames=request.frames,
                seed=request.seed,
                guidance=request.guidance,
                iterations=request.iterations,
                samples=request.samples,
                rank=request.rank,
                foot_lock=request.foot_lock,
            )
        # Written directly (`joints_json`): validating and encoding up to 16 x 196 x 22 x 3 floats the
        # generic way would cost more than a small model's generation; the schema still documents it.
        return _generation_response(engine, held.generation, request.joints_format, count_hold=held.summary())

    @app.post(
        "/v1/inpaint",
        response_model=GenerateResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(InpaintRequest),
        responses=GENERATION_RESPONSES,
    )
    def inpaint(request: InpaintRequest = _body(InpaintRequest)):
        engine = state.ready_engine()
        with _generation_errors("keep"):
            generation = engine.inpaint(
                request.text,
                request.joints,
                request.keep,
                seconds=request.seconds,
                frames=request.frames,
                seed=request.seed,
                guidance=request.guidance,
                iterations=request.iterations,
                samples=request.samples,
                align=request.align,
                rank=request.rank,
                foot_lock=request.foot_lock,
            )
        return _generation_response(engine, generation, request.joints_format)

    @app.post(
        "/v1/caption",
        response_model=CaptionResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(CaptionRequest),
        responses={**BODY_RESPONSES, **LOADING, 409: _problem("the bundle has no usable m2t (captioning) stage")},
    )
    def caption(request: CaptionRequest = _body(CaptionRequest)) -> CaptionResponse:
        """Captions of one motion or a list of them (the m2t stage: LaMP query outputs -> the LLM)."""
        engine = state.ready_engine()
        field = "joints" if request.joints is not None else "features"
        motions = request.joints if request.joints is not None else request.features
        with _caption_errors(field):
            defaults = engine.caption_defaults()
            beams = defaults["beams"] if request.beams is None else request.beams
            tokens = defaults["max_new_tokens"] if request.max_new_tokens is None else request.max_new_tokens
            captions = engine.caption(motions, beams=beams, max_new_tokens=tokens)
        return CaptionResponse(captions=captions, beams=beams, max_new_tokens=tokens)

    @app.get("/v1/libraries", dependencies=guarded)
    def libraries() -> dict:
        return {"libraries": state.library_names()}

    @app.post(
        "/v1/libraries",
        status_code=201,
        dependencies=guarded,
        openapi_extra=_documented_body(CreateRequest),
        responses={
            **BODY_RESPONSES,
            **LOADING,
            404: _problem("the service has no --library-root"),
            409: _problem("the library exists"),
        },
    )
    def create(request: CreateRequest = _body(CreateRequest)) -> dict:
        from backend.library import LibraryError, LibraryExistsError, create_library

        engine = state.ready_engine()
        path = state.library_path(request.name)
        try:
            create_library(path, engine, [])  # refuses, under the library's writer lock, one that exists
        except LibraryExistsError:
            raise HTTPException(409, detail=f"name: library {request.name!r} exists") from None
        except (LibraryError, OSError) as error:
            raise HTTPException(409, detail=f"name: library {request.name!r} cannot be made: {error}") from None
        return {"name": request.name, "count": 0}

    @app.delete(
        "/v1/libraries/{name}",
        dependencies=guarded,
        responses={**UNKNOWN_LIBRARY, 409: _problem("the library is being indexed")},
    )
    def delete(name: LIBRARY_NAME_PARAM) -> dict:
        """Remove a library: its folder, with the copies of the motions added through the service;
        files it indexed in place stay where they are."""
        from backend.library import MANIFEST, LibraryError, delete_library

        path = state.library_path(name)
        job = state.job(name)
        if job is not None and job.status == "running":
            raise HTTPException(409, detail=f"library: {name!r} is being indexed; cancel that first")
        with state._lock:
            if not (path / MANIFEST).is_file():
                raise HTTPException(404, detail=f"library: no library named {name!r}")
            try:
                delete_library(path)
            except (LibraryError, OSError) as error:
                raise HTTPException(409, detail=f"library: {name!r} cannot be removed: {error}") from None
            state._libraries.pop(name, None)
        return {"name": name, "deleted": True}

    @app.post(
        "/v1/libraries/{name}/motions",
        dependencies=guarded,
        openapi_extra=_documented_body(AddRequest),
        responses={
            **BODY_RESPONSES,
            **LOADING,
            **UNKNOWN_LIBRARY,
            409: _problem("an id the library holds with another motion, or a library that cannot be read"),
        },
    )
    def add(name: LIBRARY_NAME_PARAM, request: AddRequest = _body(AddRequest)) -> dict:
        from backend.library import LibraryError

        library = state.library(name)
        engine = state.ready_engine()
        entries = [(m.id, m.joints, m.captions, m.tags) for m in request.motions]
        with state._lock:
            with _motion_errors_as_422():
                try:
                    library = library.add_motions(engine, entries)
                except LibraryError as error:
                    raise HTTPException(409, detail=f"motions: {error}") from None
        return {"name": name, "count": len(library)}

    @app.get(
        "/v1/libraries/{name}/motions/{item_id}",
        dependencies=guarded,
        responses={
            200: {"description": "{id, frames, fps, captions, tags, joints: [T][22][3]}"},
            **LOADING,
            404: _problem("unknown library or id"),
            409: _problem(
                "the motion's file cannot be read: gone, damaged, outside the library's "
                "root, or the root is missing (names it)"
            ),
        },
    )
    def motion(name: LIBRARY_NAME_PARAM, item_id: ITEM_ID_PARAM):
        """One motion of a library as joints (features files are recovered to joints)."""
        import numpy as np

        from backend.motion.features import joints_from_features

        library = state.library(name)
        engine = state.ready_engine()
        item = library.item(item_id)
        if item is None:
            raise HTTPException(404, detail=f"id: {item_id!r} is not in library {name!r}")
        bundle = engine.bundle
        with _library_errors():
            motion = library.load_motion(item).astype(np.float64)
        try:
            if motion.ndim == 3 and motion.shape[1:] == (bundle.num_joints, 3):
                joints = motion
            elif motion.ndim == 2 and motion.shape[1] == bundle.feature_dim:
                joints = joints_from_features(motion, bundle.skeleton)
            else:
                raise ValueError(f"shape {motion.shape} is neither joints nor features")
            if not np.all(np.isfinite(joints)):
                raise ValueError("it holds NaN or inf")
        except ValueError as error:
            raise HTTPException(
                409, detail=f"library: the motion file of {item_id!r} in library {name!r} cannot be used ({error})"
            ) from None
        head = json.dumps(
            {"id": item.id, "frames": int(len(joints)), "fps": item.fps, "captions": item.captions, "tags": item.tags}
        )
        return Response(content=head[:-1] + f',"joints":{joints_json(joints)}}}', media_type="application/json")

    @app.delete(
        "/v1/libraries/{name}/motions/{item_id}",
        dependencies=guarded,
        responses={**LOADING, 404: _problem("unknown library or id"), **UNREADABLE_LIBRARY},
    )
    def remove(name: LIBRARY_NAME_PARAM, item_id: ITEM_ID_PARAM) -> dict:
        from backend.library import UnknownIdsError

        library = state.library(name)
        with state._lock, _library_errors():
            try:
                library = library.remove([item_id])  # checks the id again under the writer lock
            except UnknownIdsError:  # e.g. removed meanwhile by a concurrent request
                raise HTTPException(404, detail=f"id: {item_id!r} is not in library {name!r}") from None
        return {"name": name, "count": len(library)}

    @app.post(
        "/v1/libraries/{name}/bvh",
        status_code=202,
        response_model=IndexJob,
        dependencies=guarded,
        openapi_extra=_documented_body(BvhFolderRequest),
        responses={
            **BODY_RESPONSES,
            **LOADING,
            404: _problem("the service has no --library-root"),
            409: _problem("the library is being indexed already"),
        },
    )
    async def index_bvh(name: LIBRARY_NAME_PARAM, request: BvhFolderRequest = _body(BvhFolderRequest)) -> dict:
        """Index a folder of BVH files into the library (made when missing) in the background: every
        take (pieces of at most 196 frames) captioned by the bundle's captioner and embedded. Poll
        GET for progress; a file of an unknown skeleton fails the job, naming it and the joints it lacks."""
        return (await run_in_threadpool(state.start_indexing, name, request.folder, request.replace)).state()

    @app.get(
        "/v1/libraries/{name}/bvh",
        response_model=IndexJob,
        dependencies=guarded,
        responses={404: _problem("no folder was indexed into this library since the service started")},
    )
    async def indexing(name: LIBRARY_NAME_PARAM) -> dict:
        job = state.job(name)
        if job is None:
            raise HTTPException(404, detail=f"library: nothing was indexed into {name!r} since the service started")
        return job.state()

    @app.delete(
        "/v1/libraries/{name}/bvh",
        response_model=IndexJob,
        dependencies=guarded,
        responses={404: _problem("no folder was indexed into this library since the service started")},
    )
    async def cancel_indexing(name: LIBRARY_NAME_PARAM) -> dict:
        """Cancel the indexing in progress (it stops at its next batch; nothing of it is written)."""
        job = state.job(name)
        if job is None:
            raise HTTPException(404, detail=f"library: nothing was indexed into {name!r} since the service started")
        job.cancel.set()
        if job.thread is not None:
            await run_in_threadpool(job.thread.join, 30)
        return job.state()

    add_sequence_routes(app, state, guarded)  # /v1/sequence and its jobs (backend.sequence_service)
    add_path_routes(app, state, guarded)  # /v1/path and its jobs (backend.path_service)
    return app


def service_app(state: ServiceState, token: str):
    """The ASGI application `serve` runs: the Host checked first, then the token, then the body's
    size, then the API."""
    return LoopbackHostOnly(
        TokenRequired(BodyLimit(create_app(state, token), MAX_BODY_BYTES), token, MAX_BODY_BYTES), MAX_BODY_BYTES
    )


# -- running ---------------------------------------------------------------------------------------
def bind_loopback(host: str, port: int) -> socket.socket:
    if host not in LOOPBACK_HOSTS:
        raise HostNotAllowed(
            f"--host {host!r} refused: the service binds only to loopback ({', '.join(LOOPBACK_HOSTS)})"
        )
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


def _exit_soon(seconds: float, code: int = 0) -> None:
    """End the process `seconds` from now whatever still runs: a request's forward pass cannot be
    interrupted, and the interpreter would wait for its worker thread at exit."""

    def leave():
        time.sleep(seconds)
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)

    threading.Thread(target=leave, name="exit-deadline", daemon=True).start()


def _watch_parent(server, parent: int, watched: int | None = None, grace: float = PARENT_EXIT_GRACE_SECONDS) -> None:
    """Stop the server when the process that launched us is gone (we were re-parented), or when the
    `watched` process (--parent-pid, e.g. Blender behind a launcher) has exited: a graceful stop if
    it is quick, and the process ends `grace` seconds later in any case."""
    while not server.should_exit:
        if os.getppid() != parent or (watched is not None and not _process_alive(watched)):
            server.should_exit = True
            _exit_soon(grace)
            return
        time.sleep(PARENT_POLL_SECONDS)


def _announce_when_started(server, port: int, token: str) -> None:
    while not server.started and not server.should_exit:
        time.sleep(0.02)
    if server.started:
        sys.stdout.write(json.dumps({"port": port, "token": token}) + "\n")
        sys.stdout.flush()


def serve(
    host: str = "127.0.0.1",
    port: int = 0,
    bundle: str | None = None,
    libraries: str | None = None,
    batching: bool = True,
    parent_pid: int | None = None,
    precision: str = "fp32",
) -> int:
    """Run until SIGTERM / SIGINT, or until the launching process (or `parent_pid`) is gone."""
    import uvicorn

    from backend import connections
    from backend.generation import check_precision

    if parent_pid is not None and not _process_alive(parent_pid):
        raise ValueError(f"--parent-pid {parent_pid}: no such process")
    check_precision(precision, "--precision")
    limits = connections.raise_open_file_limit()
    connections.collapse_repeated_log_lines()
    sock = bind_loopback(host, port)
    token = secrets.token_urlsafe(32)
    state = ServiceState(bundle, libraries, batching=batching, precision=precision)
    app = service_app(state, token)
    protocol = connections.guarded_protocol(max_connections=connections.connection_cap(limits[0]))
    config = uvicorn.Config(
        app,
        log_level="warning",
        access_log=False,
        lifespan="off",
        http=protocol,
        timeout_graceful_shutdown=SHUTDOWN_GRACE_SECONDS,
    )
    server = uvicorn.Server(config)
    threading.Thread(target=state.load, name="load-models", daemon=True).start()
    threading.Thread(
        target=_watch_parent, args=(server, os.getppid(), parent_pid), name="watch-parent", daemon=True
    ).start()
    threading.Thread(
        target=_announce_when_started, args=(server, sock.getsockname()[1], token), name="announce", daemon=True
    ).start()
    server.run(sockets=[sock])
    return 0
