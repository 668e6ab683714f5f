"""The service's application: `create_app` (FastAPI: the bearer scheme, the 422 answers, the OpenAPI
document with the bodies the routes read themselves, and the routes of backend.service.routes) and
`service_app`, the same behind the guards of backend.service.guards."""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.service.bodies import _location, _one_line, _without_field_name
from backend.service.errors import COMMON_RESPONSES
from backend.service.guards import UNAUTHORISED, BodyLimit, LoopbackHostOnly, TokenRequired, token_matches
from backend.service.limits import MAX_BODY_BYTES, MAX_REPORTED_ERRORS
from backend.service.schemas import BODY_MODELS

if TYPE_CHECKING:
    from backend.service.state import ServiceState


def create_app(state: ServiceState, token: str) -> FastAPI:
    from backend.service import paths, sequences
    from backend.service.routes import captions, generation, health, libraries, path, sequence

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
                [(m, "validation") for m in (*BODY_MODELS, *sequences.BODY_MODELS, *paths.BODY_MODELS)],
                ref_template="#/components/schemas/{model}",
            )
            schema.setdefault("components", {}).setdefault("schemas", {}).update(definitions.get("$defs", {}))
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = document

    for routes in (health, libraries, captions, generation, sequence, path):
        routes.add_routes(app, state, guarded)
    return app


def service_app(state: ServiceState, token: str) -> LoopbackHostOnly:
    """The ASGI application `serve` runs: the Host checked first, then the token, then the body's
    size, then the API."""
    return LoopbackHostOnly(
        TokenRequired(BodyLimit(create_app(state, token), MAX_BODY_BYTES), token, MAX_BODY_BYTES), MAX_BODY_BYTES
    )
