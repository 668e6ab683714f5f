"""What the models' and the libraries' errors become over HTTP (409 for what the bundle or a library
cannot do, 422 for what a request asks that the models cannot make), and the error answers the
OpenAPI document lists per route.
"""

from __future__ import annotations

from contextlib import contextmanager

from fastapi import HTTPException
from fastapi.exceptions import RequestValidationError

from backend.service.schemas import Problem, ValidationProblem


@contextmanager
def _motion_errors_as_422(field: str = "joints"):
    """Motions that pass the schema but not the motion math (e.g. too short to encode) are the
    client's error: 422 on the joints field, like every other validation failure."""
    try:
        yield
    except ValueError as error:
        raise RequestValidationError([{"loc": ("body", field), "msg": str(error), "type": "value_error"}]) from None


@contextmanager
def _library_errors(what: str = "library"):
    """A library that cannot be read (a damaged or missing file, a source outside its root) is a 409
    naming the file."""
    from backend.library import LibraryError

    try:
        yield
    except LibraryError as error:
        raise HTTPException(409, detail=f"{what}: {error}") from None


@contextmanager
def _generation_errors(field: str = "body"):
    """The bundle without a usable t2m stage is a 409; a request the models cannot serve (a length
    the length estimator must guess but cannot, kept ranges past the input) a 422 on its field."""
    from backend.service.engine import StageMissingError

    try:
        yield
    except StageMissingError as error:
        raise HTTPException(409, detail=f"t2m: {error}") from None
    except ValueError as error:
        message = str(error)
        named = message.split(maxsplit=1)[0].rstrip(":").split("[", 1)[0] if message else ""
        location = (
            named if named in ("text", "seconds", "frames", "keep", "joints", "guidance", "iterations") else field
        )
        raise RequestValidationError([{"loc": ("body", location), "msg": message, "type": "value_error"}]) from None


@contextmanager
def _caption_errors(field: str):
    """No usable m2t stage (missing, damaged, or a captioner that cannot load) is a 409; a motion
    the models cannot take (too short, features of the wrong width) a 422 on its field."""
    from backend.bundle import BundleError
    from backend.service.engine import StageMissingError

    try:
        yield
    except StageMissingError as error:
        raise HTTPException(409, detail=f"m2t: {error}") from None
    except BundleError as error:
        raise HTTPException(409, detail=f"m2t: the bundle cannot caption: {error}") from None
    except ValueError as error:
        raise RequestValidationError([{"loc": ("body", field), "msg": str(error), "type": "value_error"}]) from None


def _problem(description: str) -> dict:
    return {"description": description, "model": Problem}


# Every operation: the token and the Host header are checked first.
COMMON_RESPONSES = {401: _problem("missing or wrong token"), 403: _problem("the Host header is not a loopback name")}
BODY_RESPONSES = {
    413: _problem("body over 32 MB"),
    422: {"description": "invalid request: the problems found, at most one per field", "model": ValidationProblem},
}
LOADING = {503: _problem("models loading")}
UNKNOWN_LIBRARY = {404: _problem("unknown library")}
UNREADABLE_LIBRARY = {409: _problem("the library cannot be read (names the file)")}
GENERATION_RESPONSES = {**BODY_RESPONSES, **LOADING, 409: _problem("the bundle has no usable t2m stage")}
