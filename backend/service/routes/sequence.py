"""POST /v1/sequence and its jobs (POST /v1/sequence/jobs, GET and DELETE /v1/sequence/jobs/{id}): see
backend.service.sequences."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from backend.service.bodies import _body, _documented_body
from backend.service.errors import GENERATION_RESPONSES, _problem
from backend.service.sequences import (
    CANCEL_WAIT_SECONDS,
    JOB_ID_PARAM,
    MAX_RUNNING_SEQUENCES,
    UNKNOWN_JOB,
    SequenceJob,
    SequenceJobState,
    SequenceRequest,
    SequenceResponse,
    _made,
    sequence_jobs,
    sequence_json,
)

if TYPE_CHECKING:
    from backend.service.engine import Engine
    from backend.service.state import ServiceState


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """The sequence endpoints on `app` (create_app's), answered from `state`'s engine."""
    jobs = sequence_jobs()
    state.sequence_jobs = jobs  # (for tests and shutdown to see)

    def start(engine: Engine, request: SequenceRequest) -> SequenceJob:
        return jobs.start(
            lambda key: SequenceJob(key, request), lambda job: job.make(engine), lambda key: f"sequence-{key[:8]}"
        )

    @app.post(
        "/v1/sequence",
        response_model=SequenceResponse,
        dependencies=guarded,
        openapi_extra=_documented_body(SequenceRequest),
        responses=GENERATION_RESPONSES,
    )
    def sequence(request: SequenceRequest = _body(SequenceRequest)):
        """One continuous motion of the segments in order: each later segment in-painted after the motion so
        far, seams blended, the skeleton fit and the foot lock once over the whole. For progress and cancel,
        POST /v1/sequence/jobs instead."""
        engine = state.ready_t2m_engine()
        result, guidance, iterations = _made(engine, request)
        return Response(
            content=sequence_json(result, request.seed, guidance, iterations, request.foot_lock, request.joints_format),
            media_type="application/json",
        )

    @app.post(
        "/v1/sequence/jobs",
        status_code=202,
        response_model=SequenceJobState,
        dependencies=guarded,
        openapi_extra=_documented_body(SequenceRequest),
        responses={
            **GENERATION_RESPONSES,
            409: _problem(f"no usable t2m stage, or {MAX_RUNNING_SEQUENCES} sequences are being made already"),
        },
    )
    async def start_sequence(request: SequenceRequest = _body(SequenceRequest)):
        """Make a sequence in the background (the body of POST /v1/sequence): poll GET for its progress
        and, once done, its result; DELETE cancels it."""
        engine = await run_in_threadpool(state.ready_t2m_engine)
        job = await run_in_threadpool(start, engine, request)
        return Response(content=job.state_json(), status_code=202, media_type="application/json")

    @app.get("/v1/sequence/jobs/{job_id}", response_model=SequenceJobState, dependencies=guarded, responses=UNKNOWN_JOB)
    def sequence_state(job_id: JOB_ID_PARAM):
        return Response(content=jobs.get(job_id).state_json(), media_type="application/json")

    @app.delete(
        "/v1/sequence/jobs/{job_id}", response_model=SequenceJobState, dependencies=guarded, responses=UNKNOWN_JOB
    )
    async def cancel_sequence(job_id: JOB_ID_PARAM):
        """Cancel a sequence: it stops before its next segment (the one in flight is finished first) and
        keeps nothing; a finished job stays as it was."""
        job = await run_in_threadpool(jobs.cancel, job_id, CANCEL_WAIT_SECONDS)
        return Response(content=job.state_json(), media_type="application/json")
