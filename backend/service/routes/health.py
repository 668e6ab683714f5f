"""GET /v1/openapi.json and GET /v1/health: what the service is and whether its models are ready."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI

if TYPE_CHECKING:
    from backend.service.state import ServiceState


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """The document (behind the token like every route) and the health answer."""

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
