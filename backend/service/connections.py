"""Connection-level guards of the local service (issue #37, item 2): any local user can open
connections to it, token or not, so connections must not be able to use up its open files.

- A connection that has not sent a complete request head within HEADER_TIMEOUT_S of opening (or of
  its previous answer) is closed: uvicorn has no such timeout, and a stalled connection would keep
  its file descriptor forever.
- Open connections are capped below the open-file limit: past the cap a new connection is answered
  503 and closed at once (uvicorn's `limit_concurrency` answers only after reading the request, so
  it saves no descriptor).
- The soft open-file limit is raised to the hard limit at start (macOS starts processes at 256).
- A log line repeated (e.g. "Too many open files" from every failed accept) is written once, then,
  when a minute has passed, once more with the count of the repeats it stood for.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import asyncio
    from collections.abc import Callable, Iterable

    from uvicorn.protocols.http.h11_impl import H11Protocol

HEADER_TIMEOUT_S = 5.0
MAX_CONNECTIONS = 1000
RESERVED_FILES = 96  # models, libraries (16 open at most), pipes, the listening socket, ...
REPEAT_WINDOW_S = 60.0
_BUSY_BODY = b'{"detail":"too many open connections","error":"connection: too many open"}'
BUSY = (
    b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nconnection: close\r\n"
    b"content-length: " + str(len(_BUSY_BODY)).encode() + b"\r\n\r\n" + _BUSY_BODY
)


def raise_open_file_limit() -> tuple[int, int]:
    """Raise the soft limit on open files to the hard limit (or as far as the system allows); the
    (soft, hard) limits in force afterwards. Nothing happens where there is no such limit (Windows)."""
    try:
        import resource
    except ImportError:  # Windows
        return (8192, 8192)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    infinite = resource.RLIM_INFINITY
    # macOS refuses RLIM_INFINITY (and anything past kern.maxfilesperproc) as a soft limit
    for target in ([hard] if hard != infinite else []) + [1 << 20, 10240]:
        if hard != infinite and target > hard:
            continue
        if soft == infinite or target <= soft:
            break
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            break
        except (ValueError, OSError):
            continue
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    infinite = resource.RLIM_INFINITY
    return (1 << 20 if soft == infinite else soft, 1 << 20 if hard == infinite else hard)


def connection_cap(soft_limit: int) -> int:
    """How many connections may be open at once under `soft_limit` open files."""
    return max(8, min(MAX_CONNECTIONS, soft_limit - RESERVED_FILES))


class RepeatCollapser(logging.Filter):
    """Lets the first of identical log records (same logger, first line, exception type and errno)
    through and drops those that follow within `window` seconds; when the window closes, one line
    says how many were dropped (and the next one after it is let through again)."""

    SUMMARY = "lamp_repeat_summary"  # the attribute that marks a summary record (never dropped)

    def __init__(
        self, window: float = REPEAT_WINDOW_S, clock: Callable[[], float] = time.monotonic, summarise: bool = True
    ):
        super().__init__()
        self.window, self.clock, self.summarise = window, clock, summarise
        self._seen: dict[tuple, list] = {}  # key -> [window start, repeats dropped in it]
        self._lock = threading.Lock()

    @staticmethod
    def key(record: logging.LogRecord) -> tuple:
        exc = record.exc_info[1] if record.exc_info else None
        text = str(record.msg).split("\n", 1)[0]
        return record.name, text, type(exc).__name__ if exc else None, getattr(exc, "errno", None)

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, self.SUMMARY, False):
            return True
        key, now = self.key(record), self.clock()
        with self._lock:
            seen = self._seen.get(key)
            if seen is not None and now - seen[0] < self.window:
                seen[1] += 1
                if seen[1] == 1 and self.summarise:  # the first one dropped: say how many when the window ends
                    timer = threading.Timer(self.window - (now - seen[0]), self._summarise, (key, record))
                    timer.daemon = True
                    timer.start()
                return False
            repeats = seen[1] if seen is not None else 0
            self._seen[key] = [now, 0]
            if len(self._seen) > 1000:  # forget the oldest
                for old in sorted(self._seen, key=lambda k: self._seen[k][0])[:500]:
                    del self._seen[old]
        if repeats:
            record.msg = f"{record.msg} (and {repeats} more like it in the last {self.window:.0f} s, not shown)"
        return True

    def _summarise(self, key: tuple, record: logging.LogRecord) -> None:
        with self._lock:
            seen = self._seen.get(key)
            repeats = seen[1] if seen is not None else 0
            if seen is not None:
                seen[1] = 0
        if repeats:
            logging.getLogger(record.name).log(
                record.levelno,
                "%s: repeated %d more times in %g s (not shown)",
                key[1],
                repeats,
                self.window,
                extra={self.SUMMARY: True},
            )

    def repeats(self) -> int:
        with self._lock:
            return sum(count for _, count in self._seen.values())


COLLAPSER = RepeatCollapser()


def collapse_repeated_log_lines(
    loggers: Iterable[str] = ("", "asyncio", "uvicorn", "uvicorn.error"),
) -> RepeatCollapser:
    """Install the collapser on the loggers the service writes through (a filter on a logger sees the
    records logged on it, so each one gets it) and on the last-resort handler."""
    for name in loggers:
        logger = logging.getLogger(name)
        if COLLAPSER not in logger.filters:
            logger.addFilter(COLLAPSER)
    if logging.lastResort is not None and COLLAPSER not in logging.lastResort.filters:
        logging.lastResort.addFilter(COLLAPSER)
    return COLLAPSER


def guarded_protocol(
    max_connections: int = MAX_CONNECTIONS, header_timeout: float = HEADER_TIMEOUT_S
) -> type[H11Protocol]:
    """uvicorn's h11 protocol with the header timeout and the connection cap."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        refused = 0  # connections answered "busy" (for tests)

        def connection_made(self, transport: asyncio.Transport) -> None:
            self._header_timer = None
            self._waiting_since_cycle = None
            self._refused = len(self.server_state.connections) >= max_connections
            if self._refused:
                type(self).refused += 1
                self.transport = transport
                logging.getLogger("uvicorn.error").warning(
                    "too many open connections (%d): refusing new ones until some close", max_connections
                )
                transport.write(BUSY)
                transport.close()
                return
            super().connection_made(transport)
            self._arm_header_timer()

        def _arm_header_timer(self) -> None:
            self._cancel_header_timer()
            self._waiting_since_cycle = self.cycle  # a new request head makes a new cycle
            self._header_timer = self.loop.call_later(header_timeout, self._header_timeout)

        def _cancel_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self.cycle is self._waiting_since_cycle and not self.transport.is_closing():
                self.transport.close()  # no request head arrived in time

        def data_received(self, data: bytes) -> None:
            if self._refused:
                return
            super().data_received(data)
            if self._header_timer is not None and self.cycle is not self._waiting_since_cycle:
                self._cancel_header_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_header_timer()  # the next request's head must come in time too

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:
                return
            self._cancel_header_timer()
            super().connection_lost(exc)

        def shutdown(self) -> None:
            if not self._refused:
                super().shutdown()

    return GuardedH11Protocol
