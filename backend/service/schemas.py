"""The request and response bodies of the service's routes, as the OpenAPI document shows them
(the sequence and path bodies are in backend.service.sequences and backend.service.paths).
"""

from __future__ import annotations

import os
from typing import Annotated, Literal, Optional, Union

from fastapi import Path as PathParam
from pydantic import BaseModel, Field, StrictBool, StrictFloat, field_validator, model_validator

from backend.service.fields import (
    STORED_TEXT_PATTERN,
    TEXT_SCHEMA,
    CaptionFeatures,
    CaptionJoints,
    GuidanceOption,
    InpaintJoints,
    IterationsOption,
    JointsFormatOption,
    MotionJoints,
    _absent_by_default,
    _bounded,
    _check_text,
    _check_texts,
    _text_schema,
)
from backend.service.limits import (
    LIBRARY_NAME,
    MAX_ADDED_MOTIONS,
    MAX_BEAMS,
    MAX_CAPTION_TOKENS,
    MAX_FRAMES,
    MAX_K,
    MAX_KEEP_RANGES,
    MAX_SAMPLES,
    MAX_SECONDS,
    MAX_SEED,
    MAX_STORED_TEXT_CHARS,
    MAX_TEXT_CHARS,
)
from backend.text_checks import encoding_problem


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
    def _text(cls, value: str):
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
    guidance: GuidanceOption = None
    iterations: IterationsOption = None
    samples: _bounded(ge=1, le=MAX_SAMPLES) = Field(1, description=f"motions to generate, at most {MAX_SAMPLES}")
    rank: StrictBool = Field(
        False, description="order the samples best first by LaMP's match to the text (each sample's 'match' cosine)"
    )
    foot_lock: StrictBool = Field(
        True,
        description="pin planted feet where they landed (the generated feet slide); the "
        "motion is fitted onto the bundle's skeleton either way",
    )
    joints_format: JointsFormatOption = "list"

    @field_validator("text")
    @classmethod
    def _text(cls, value: str):
        return _check_text(value)

    @field_validator("frames")
    @classmethod
    def _frames(cls, value: int | None):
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
    def _keep(cls, value: list[list[int]]):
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
    def _texts(cls, values: list[str]):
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
    def _folder(cls, value: str):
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


LIBRARY_NAME_PARAM = Annotated[str, PathParam(pattern=LIBRARY_NAME, description="a library name")]
ITEM_ID_PARAM = Annotated[str, PathParam(pattern=LIBRARY_NAME, description="a motion id")]
