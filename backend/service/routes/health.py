"""GET /v1/openapi.json and GET /v1/health: what the service is, whether its models are ready, and the
limits it holds requests to."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI

from backend.sequence import MAX_SEGMENTS, MAX_TOTAL_SECONDS
from backend.service import limits, paths, sequences

if TYPE_CHECKING:
    from backend.service.state import ServiceState


def served_limits() -> dict:
    """The request limits a client needs to know, by name: `max_*` the most a request may hold or ask
    for, `min_*` the least. Each is read from the module that enforces it (docs/design.md §3); the
    bundle's own limits (its fps, each stage's max_frames) are in health's "bundle"."""
    return {
        "max_text_chars": limits.MAX_TEXT_CHARS,
        "max_frames": limits.MAX_FRAMES,
        "min_joint_frames": limits.MIN_JOINT_FRAMES,
        "min_feature_frames": limits.MIN_FEATURE_FRAMES,
        "max_seconds": limits.MAX_SECONDS,
        "max_samples": limits.MAX_SAMPLES,
        "max_seed": limits.MAX_SEED,
        "max_iterations": limits.MAX_ITERATIONS,
        "max_guidance": limits.MAX_GUIDANCE,
        "max_keep_ranges": limits.MAX_KEEP_RANGES,
        "max_k": limits.MAX_K,
        "max_caption_motions": limits.MAX_CAPTION_MOTIONS,
        "max_beams": limits.MAX_BEAMS,
        "max_caption_tokens": limits.MAX_CAPTION_TOKENS,
        "max_added_motions": limits.MAX_ADDED_MOTIONS,
        "max_stored_text_chars": limits.MAX_STORED_TEXT_CHARS,
        "max_coordinate": limits.MAX_COORDINATE,
        "max_body_bytes": limits.MAX_BODY_BYTES,
        "max_segments": MAX_SEGMENTS,
        "min_segment_seconds": sequences.MIN_SEGMENT_SECONDS,
        "max_sequence_seconds": MAX_TOTAL_SECONDS,
        "max_path_points": paths.MAX_PATH_POINTS,
        "max_path_metres": paths.MAX_PATH_METRES,
    }


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """The document (behind the token like every route) and the health answer."""

    @app.get("/v1/openapi.json", dependencies=guarded)
    async def openapi() -> dict:
        return app.openapi()

    served = served_limits()  # fixed for the process's life: made once

    # async: answered on the event loop, so a long caption or generation holding every worker thread
    # cannot make the service look dead to a client's short health timeout
    @app.get("/v1/health", dependencies=guarded)
    async def health() -> dict:
        body = {"status": state.status, "libraries": state.library_names(), "limits": served}
        if state.engine is not None:
            body["bundle"] = state.engine.info()
        if state.error:
            body["error"] = state.error
        return body
