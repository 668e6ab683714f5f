"""The fields of the request bodies that need more than a type: motions as coordinate arrays, prompt
and stored texts, strict JSON integers; each validated into its value and documented as JSON Schema.
"""

from __future__ import annotations

from itertools import chain
from typing import TYPE_CHECKING, Annotated, Any, Literal, Optional

from pydantic import BeforeValidator, Field, PlainValidator, WithJsonSchema

from backend.service.limits import (
    MAX_CAPTION_MOTIONS,
    MAX_COORDINATE,
    MAX_FRAMES,
    MAX_GUIDANCE,
    MAX_ITERATIONS,
    MAX_STORED_TEXT_CHARS,
    MAX_TEXT_CHARS,
    MIN_FEATURE_FRAMES,
    MIN_JOINT_FRAMES,
)
from backend.text_checks import encoding_problem, text_problem

if TYPE_CHECKING:
    import numpy as np  # imported where used: the service starts before numpy is needed


# -- coordinate arrays ----------------------------------------------------------------------------
# A coordinate field is read straight into numpy: the types of all its numbers are collected by C
# iteration (no Python loop per number), the array made by numpy, its shape and bounds checked by
# numpy. Only when that finds a problem does a Python walk look for the first bad frame to name it
# (and stops there): a field reports one problem, whatever its size.
_NUMBERS = frozenset((float, int))


def _kind(value: Any) -> str:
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


def _clip(value: Any, sizes: tuple, min_frames: int) -> "np.ndarray":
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


def _depth(value: Any) -> int:
    """How deep the first number sits (or the first empty list ends): a clip of joints is 3."""
    depth, first = 0, value
    while isinstance(first, list) and first:
        first, depth = first[0], depth + 1
    return depth


def _clips(value: Any, sizes: tuple, min_frames: int) -> list:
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


# -- texts and integers -----------------------------------------------------------------------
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


def _json_integer(value: Any):
    """JSON Schema's integers include 94.0 (a number whose fraction is zero): taken as 94. A boolean
    or a string stays what it is, for the strict check to refuse."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**63:
        return int(value)
    return value


def _bounded(**constraints):
    """A strict JSON integer with bounds (inside the type, so that an optional one documents them)."""
    return Annotated[int, Field(strict=True, **constraints), BeforeValidator(_json_integer)]


# The decoding options every generating request takes (/v1/generate, /v1/sequence, /v1/path).
GuidanceOption = Annotated[
    Optional[float],
    Field(
        ge=0,
        le=MAX_GUIDANCE,
        allow_inf_nan=False,
        strict=True,
        description="eq. 4's alpha (0 = purely conditional); default from the bundle",
    ),
]
IterationsOption = Annotated[
    Optional[_bounded(ge=1, le=MAX_ITERATIONS)], Field(description="decoding iterations; default from the bundle")
]
JointsFormatOption = Annotated[
    Literal["list", "base64"],
    Field(
        description='how the response carries each sample\'s joints: "list" = nested [T][J][3] numbers '
        'rounded to 0.01 mm; "base64" = base64 of little-endian float32 (T, J, 3) bytes '
        '(unrounded) with the sample\'s "shape"'
    ),
]


def _absent_by_default(schema: dict) -> None:
    """An optional field that takes no null: the document shows no default (absent is absent)."""
    schema.pop("default", None)


def _text_schema(schema: dict) -> None:
    _absent_by_default(schema)
    schema.update(TEXT_SCHEMA)


def _check_texts(values: list) -> list:
    for i, value in enumerate(values):  # stored as given (an empty caption included), so it must encode
        if len(value) > MAX_STORED_TEXT_CHARS:
            raise ValueError(f"item {i} has {len(value)} characters; at most {MAX_STORED_TEXT_CHARS}")
        problem = encoding_problem(value)
        if problem is not None:
            raise ValueError(f"item {i} {problem}")
    return values
