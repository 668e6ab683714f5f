"""POST /v1/generate and POST /v1/inpaint: motion from text, and in-painted between kept frames."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI

from backend.service.answers import _generation_response
from backend.service.bodies import _body, _documented_body
from backend.service.errors import GENERATION_RESPONSES, _generation_errors
from backend.service.schemas import GenerateRequest, GenerateResponse, InpaintRequest

if TYPE_CHECKING:
    from backend.service.state import ServiceState


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """Generation and in-painting, answered from `state`'s engine."""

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
