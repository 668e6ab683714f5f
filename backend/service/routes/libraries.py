"""POST /v1/search and the /v1/libraries routes: motion libraries listed, made, removed, added to,
read from and searched, and folders of BVH files indexed into them in the background.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

from fastapi import FastAPI, HTTPException
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from backend.service.answers import joints_json
from backend.service.bodies import _body, _documented_body
from backend.service.errors import (
    BODY_RESPONSES,
    LOADING,
    UNKNOWN_LIBRARY,
    UNREADABLE_LIBRARY,
    _library_errors,
    _motion_errors_as_422,
    _problem,
)
from backend.service.schemas import (
    ITEM_ID_PARAM,
    LIBRARY_NAME_PARAM,
    AddRequest,
    BvhFolderRequest,
    CreateRequest,
    Hit,
    IndexJob,
    SearchRequest,
    SearchResponse,
)

if TYPE_CHECKING:
    from backend.service.state import ServiceState

INDEXING_CANCEL_WAIT_SECONDS = 30  # the batch in flight is finished first


def add_routes(app: FastAPI, state: ServiceState, guarded: list) -> None:
    """The library routes and search, on `state`'s libraries and engine."""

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
        if state.indexing.running(name):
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
        return state.indexing.get(name).state()

    @app.delete(
        "/v1/libraries/{name}/bvh",
        response_model=IndexJob,
        dependencies=guarded,
        responses={404: _problem("no folder was indexed into this library since the service started")},
    )
    async def cancel_indexing(name: LIBRARY_NAME_PARAM) -> dict:
        """Cancel the indexing in progress (it stops at its next batch; nothing of it is written)."""
        return (await run_in_threadpool(state.indexing.cancel, name, INDEXING_CANCEL_WAIT_SECONDS)).state()
