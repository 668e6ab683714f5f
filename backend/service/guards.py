"""The ASGI guards around the API, outermost first: a loopback Host header (403), the launch token
(401, before the body is read), the body's size (413). Each answers in JSON itself, without the app.
"""

from __future__ import annotations

import json
import secrets
from typing import TYPE_CHECKING

from backend.service.limits import LOOPBACK_HOST_NAMES

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Receive, Scope, Send

UNAUTHORISED = "authorization: missing or wrong bearer token"


def token_matches(given: str, token: str) -> bool:
    """Constant-time comparison of a presented bearer token with the launch token."""
    return secrets.compare_digest(given.encode("utf-8", "surrogatepass"), token.encode())


def _bearer_token(scope: Scope) -> str | None:
    for name, value in scope.get("headers") or []:
        if name == b"authorization":
            scheme, _, credentials = value.decode("latin-1").partition(" ")
            return credentials.strip() if scheme.lower() == "bearer" else None
    return None


async def _answer(send: Send, status: int, body: dict, headers: tuple = ()) -> None:
    data = json.dumps(body).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": data})


def host_is_loopback(value: bytes | None) -> bool:
    """Whether a Host header names this machine's loopback (127.0.0.1, localhost, [::1], any port).
    A request without one (HTTP/1.0) passes: browsers, whose pages DNS rebinding turns against
    local services, always send it."""
    if value is None:
        return True
    host = value.decode("latin-1").strip().lower()
    if host.startswith("["):
        name, _, port = host.partition("]")
        name, port = name + "]", port[1:] if port.startswith(":") else port
    else:
        name, _, port = host.partition(":")
    return name in LOOPBACK_HOST_NAMES and (port == "" or (port.isdigit() and len(port) <= 5))


class LoopbackHostOnly:
    """ASGI middleware, outermost: 403 for a request whose Host header is not a loopback name or
    address (a page served from a rebound domain name sends that name)."""

    def __init__(self, app: ASGIApp, drain_limit: int):
        self.app, self.drain_limit = app, drain_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        hosts = [value for name, value in scope.get("headers") or [] if name == b"host"]
        if len(hosts) <= 1 and host_is_loopback(hosts[0] if hosts else None):
            return await self.app(scope, receive, send)
        await _drain(receive, self.drain_limit)
        message = "host: the service answers only requests for 127.0.0.1, localhost or [::1]"
        await _answer(send, 403, {"detail": message, "error": message})


class TokenRequired:
    """ASGI middleware: a request without the launch token is answered 401 before its body is read
    or parsed, so neither a 413 nor a 422 tells an unauthorised caller anything."""

    def __init__(self, app: ASGIApp, token: str, drain_limit: int):
        self.app, self.token, self.drain_limit = app, token, drain_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = _bearer_token(scope)
        if given is not None and token_matches(given, self.token):
            return await self.app(scope, receive, send)
        await _drain(receive, self.drain_limit)
        await _answer(send, 401, {"detail": UNAUTHORISED, "error": UNAUTHORISED}, ((b"www-authenticate", b"Bearer"),))


async def _drain(receive: Receive, limit: int | None = None) -> None:
    """Read the rest of the body (at most `limit` bytes): a client that is still sending would
    otherwise see a broken pipe instead of the answer."""
    received = 0
    while limit is None or received <= limit:
        message = await receive()
        if message["type"] != "http.request" or not message.get("more_body", False):
            return
        received += len(message.get("body", b""))


class BodyLimit:
    """ASGI middleware: 413 for bodies over the limit, by Content-Length or, for a streamed body,
    once more than the limit has arrived (the body is read here first, then handed on whole)."""

    def __init__(self, app: ASGIApp, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit():
            if int(length) > self.limit:
                await _drain(receive)
                return await self._reject(send)
            return await self.app(scope, receive, send)  # the server stops at Content-Length
        # No length given (chunked): read it here, so that going over the limit is a 413 and not an
        # error inside the framework's own body reading.
        parts, received = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            parts.append(message.get("body", b""))
            received += len(parts[-1])
            if received > self.limit:
                await _drain(receive)
                return await self._reject(send)
            if not message.get("more_body", False):
                break
        whole = {"type": "http.request", "body": b"".join(parts), "more_body": False}
        handed = False

        async def replay():
            nonlocal handed
            if not handed:
                handed = True
                return whole
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, send: Send):
        await _answer(
            send,
            413,
            {"detail": f"body: larger than the limit of {self.limit // (1024 * 1024)} MB", "error": "body: too large"},
        )
