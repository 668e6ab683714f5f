"""POST /v1/path and its jobs (POST /v1/path/jobs, GET and DELETE /v1/path/jobs/{id}): see
backend.service.paths."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from backend.service.bodies import _body, _documented_body
from backend.service.errors import GENERATION_RESPONSES, _problem
from backend.service.paths import (
    CANCEL_WAIT_SECONDS,
    JOB_ID_PARAM,
    MAX_RUNNING_PATHS,
    UNKNOWN_JOB,
    PathJob,
    PathJobState,
    PathRequest,
    PathResponse,
    _made,
    path_jobs,
    path_json,
)

if TYPE_CHECKING:
    from backend.service.engine import Engine
    from backend.service.state import ServiceState


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """The path endpoints on `app` (create_app's), answered from `state`'s engine."""
    jobs = path_jobs()
    state.path_jobs = jobs  # (for tests to see)

    def start(engine: Engine, request: PathRequest) -> PathJob:
        return jobs.start(
            lambda key: PathJob(key, request), lambda job: job.make(engine), lambda key: f"path-{key[:8]}"
        )

    @app.post(
        "/v1/path",
        response_model=PathResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(PathRequest),
        responses=GENERATION_RESPONSES,
    )
    def follow(request: PathRequest = _body(PathRequest)):
        """Locomotion for the prompt along the path: as much as the path needs at the prompt's measured speed
        (through sequences past one clip), warped onto it (travelled distance to arc length, facing to the
        tangent), then fitted and foot-locked once. For progress and cancel, POST /v1/path/jobs instead."""
        engine = state.ready_t2m_engine()
        result, guidance, iterations = _made(engine, request)
        return Response(content=path_json(result, request, guidance, iterations), media_type="application/json")

    @app.post(
        "/v1/path/jobs",
        status_code=202,
        response_model=PathJobState,
        dependencies=guarded,
        openapi_extra=_documented_body(PathRequest),
        responses={
            **GENERATION_RESPONSES,
            409: _problem(f"no usable t2m stage, or {MAX_RUNNING_PATHS} paths are being followed already"),
        },
    )
    async def start_path(request: PathRequest = _body(PathRequest)):
        """Follow a path in the background (the body of POST /v1/path): poll GET for its progress and, once
        done, its result; DELETE cancels it."""
        engine = await run_in_threadpool(state.ready_t2m_engine)
        job = await run_in_threadpool(start, engine, request)
        return Response(content=job.state_json(), status_code=202, media_type="application/json")

    @app.get("/v1/path/jobs/{job_id}", response_model=PathJobState, dependencies=guarded, responses=UNKNOWN_JOB)
    def path_state(job_id: JOB_ID_PARAM):
        return Response(content=jobs.get(job_id).state_json(), media_type="application/json")

    @app.delete("/v1/path/jobs/{job_id}", response_model=PathJobState, dependencies=guarded, responses=UNKNOWN_JOB)
    async def cancel_path(job_id: JOB_ID_PARAM):
        """Cancel a path: it stops before its next step (the one in flight is finished first) and keeps
        nothing; a finished job stays as it was."""
        job = await run_in_threadpool(jobs.cancel, job_id, CANCEL_WAIT_SECONDS)
        return Response(content=job.state_json(), media_type="application/json")
