"""POST /v1/caption and POST /v1/embed: the way back from motion (captions) and LaMP's embeddings."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI

from backend.service.bodies import _body, _documented_body
from backend.service.errors import BODY_RESPONSES, LOADING, _caption_errors, _motion_errors_as_422, _problem
from backend.service.schemas import CaptionRequest, CaptionResponse, EmbedResponse, MotionQuery

if TYPE_CHECKING:
    from backend.service.state import ServiceState


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """Embedding and captioning, answered from `state`'s engine."""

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
