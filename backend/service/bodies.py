"""Reading request bodies (counted, parsed and validated off the event loop when large) and writing
their problems the way every 422 of the service lists them.
"""

from __future__ import annotations

import json
import re
from typing import Any

from fastapi import Depends, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool

from backend.service.limits import (
    INLINE_BODY_BYTES,
    MAX_ADDED_MOTIONS,
    MAX_BODY_CONTAINERS,
    MAX_BODY_STRINGS,
    MAX_BODY_VALUES,
    MAX_REPORTED_ERRORS,
)


# -- reporting problems ------------------------------------------------------------------------
def _location(error: dict) -> str:
    # loc is ("body", field, ...); JSON errors give a character offset instead of a field
    return ".".join(str(x) for x in error.get("loc", ())[1:] if isinstance(x, str)) or "body"


def _without_field_name(location: str, message: str) -> str:
    """A message that starts by naming its own field ("keep[0] must ...", "joints must ...") says it
    once: the location already names it."""
    field = location.rsplit(".", 1)[-1]
    for prefix in (f"{field}: ", f"{field} "):
        if message.startswith(prefix):
            return message[len(prefix) :]
    return (
        re.sub(rf"^{re.escape(field)}\[(\d+)\]", r"range \1", message)
        if field == "keep"
        else re.sub(rf"^{re.escape(field)}\[(\d+)\]", r"item \1", message)
    )


def _one_line(errors: list[dict]) -> str:
    return "; ".join(f"{_location(error)}: {error.get('msg', 'invalid')}" for error in errors)


# -- reading bodies -------------------------------------------------------------------------------
def _body_error(message: str, kind: str = "value_error") -> RequestValidationError:
    return RequestValidationError([{"loc": ("body",), "msg": message, "type": kind}])


def parse_body(model: type[BaseModel], raw: bytes) -> BaseModel:
    """A request body -> the validated `model` (run on a worker thread: the event loop keeps
    answering). Refused before parsing when it holds more values, lists or objects than any request
    needs: the JSON parser would make a Python object of each."""
    values = raw.count(b",") + 1
    if values > MAX_BODY_VALUES:
        raise _body_error(f"holds about {values:,} values; a request holds at most {MAX_BODY_VALUES:,}")
    containers = raw.count(b"[") + raw.count(b"{")
    if containers > MAX_BODY_CONTAINERS:
        raise _body_error(
            f"holds about {containers:,} lists and objects; a request holds at most {MAX_BODY_CONTAINERS:,}"
        )
    strings = raw.count(b'"') // 2
    if strings > MAX_BODY_STRINGS:
        raise _body_error(
            f"holds about {strings:,} strings and field names; a request holds at most {MAX_BODY_STRINGS:,}"
        )
    if not raw.strip():
        raise _body_error("a JSON object is required", "missing")
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise _body_error(f"not valid JSON (not UTF-8: byte {error.start})", "json_invalid") from None
    except json.JSONDecodeError as error:
        raise _body_error(f"not valid JSON ({error.msg} at character {error.pos})", "json_invalid") from None
    except (ValueError, RecursionError) as error:  # e.g. an integer of more than 4,300 digits; deep nesting
        raise _body_error(f"not valid JSON ({type(error).__name__}: {str(error)[:100]})", "json_invalid") from None
    unknown: list[tuple] = []
    _unknown_fields(model, data, ("body",), unknown)
    if unknown:  # (pydantic would list each one, however many)
        raise RequestValidationError(
            [{"loc": loc, "msg": "Extra inputs are not permitted", "type": "extra_forbidden"} for loc in unknown]
        )
    try:
        return model.model_validate(data)
    except ValidationError as error:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in error.errors()]) from None


def _unknown_fields(model: type[BaseModel], data: Any, loc: tuple, found: list) -> None:
    """The fields of `data` (and of the objects nested in it that are models) that `model` does not
    have, by set arithmetic on the keys: the count is exact, the locations listed are the first 20."""
    import typing

    if not isinstance(data, dict):
        return
    extra = len(data.keys() - model.model_fields.keys())
    if extra:
        listed = [key for key in data if key not in model.model_fields][:MAX_REPORTED_ERRORS]
        found.extend((*loc, key) for key in listed)
        found.extend([()] * (extra - len(listed)))  # counted, not listed
    for name, info in model.model_fields.items():
        value, kind = data.get(name), info.annotation
        if typing.get_origin(kind) is list and isinstance(value, list) and len(value) <= MAX_ADDED_MOTIONS:
            inner = typing.get_args(kind)[0]
            if isinstance(inner, type) and issubclass(inner, BaseModel):
                for index, item in enumerate(value):
                    _unknown_fields(inner, item, (*loc, name, index), found)


def _body(model: type[BaseModel]):
    """A route parameter: the request's body as `model`, parsed and validated off the event loop."""

    async def read(request: Request):
        raw = await request.body()
        if len(raw) <= INLINE_BODY_BYTES:  # a few milliseconds at most: not worth a thread hop
            return parse_body(model, raw)
        return await run_in_threadpool(parse_body, model, raw)

    read.__name__ = f"read_{model.__name__}"
    return Depends(read)


def _documented_body(model: type[BaseModel]) -> dict:
    """`openapi_extra` of a route whose body `_body` reads: the request body the document shows."""
    return {
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}},
        }
    }
