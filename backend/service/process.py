"""Running the service: bound to loopback only, the launch line {port, token} printed once it accepts
connections, the models loaded in the background, stopped on SIGTERM or when the launching process
(or --parent-pid) is gone, whatever still runs.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import sys
import threading
import time
from typing import TYPE_CHECKING

from backend.service.limits import (
    LOOPBACK_HOSTS,
    PARENT_EXIT_GRACE_SECONDS,
    PARENT_POLL_SECONDS,
    SHUTDOWN_GRACE_SECONDS,
)

if TYPE_CHECKING:
    import uvicorn


class HostNotAllowed(ValueError):
    """The service binds loopback only: it holds no user accounts and its token travels in clear."""


def bind_loopback(host: str, port: int) -> socket.socket:
    if host not in LOOPBACK_HOSTS:
        raise HostNotAllowed(
            f"--host {host!r} refused: the service binds only to loopback ({', '.join(LOOPBACK_HOSTS)})"
        )
    family = socket.AF_INET6 if host == "::1" else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("::1" if family == socket.AF_INET6 else "127.0.0.1", port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _process_alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) would send CTRL_C_EVENT there
        return _windows_process_alive(pid)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _windows_process_alive(pid: int) -> bool:
    import ctypes

    synchronize, wait_timeout, access_denied = 0x00100000, 0x102, 5
    kernel32 = ctypes.windll.kernel32
    handle = kernel32.OpenProcess(synchronize, False, pid)
    if not handle:
        return kernel32.GetLastError() == access_denied  # exists, owned by someone else
    try:
        return kernel32.WaitForSingleObject(handle, 0) == wait_timeout  # not yet signalled: running
    finally:
        kernel32.CloseHandle(handle)


def _exit_soon(seconds: float, code: int = 0) -> None:
    """End the process `seconds` from now whatever still runs: a request's forward pass cannot be
    interrupted, and the interpreter would wait for its worker thread at exit."""

    def leave():
        time.sleep(seconds)
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)

    threading.Thread(target=leave, name="exit-deadline", daemon=True).start()


def _watch_parent(
    server: uvicorn.Server, parent: int, watched: int | None = None, grace: float = PARENT_EXIT_GRACE_SECONDS
) -> None:
    """Stop the server when the process that launched us is gone (we were re-parented), or when the
    `watched` process (--parent-pid, e.g. Blender behind a launcher) has exited: a graceful stop if
    it is quick, and the process ends `grace` seconds later in any case."""
    while not server.should_exit:
        if os.getppid() != parent or (watched is not None and not _process_alive(watched)):
            server.should_exit = True
            _exit_soon(grace)
            return
        time.sleep(PARENT_POLL_SECONDS)


def _announce_when_started(server: uvicorn.Server, port: int, token: str) -> None:
    while not server.started and not server.should_exit:
        time.sleep(0.02)
    if server.started:
        sys.stdout.write(json.dumps({"port": port, "token": token}) + "\n")
        sys.stdout.flush()


def serve(
    host: str = "127.0.0.1",
    port: int = 0,
    bundle: str | None = None,
    libraries: str | None = None,
    batching: bool = True,
    parent_pid: int | None = None,
    precision: str = "fp32",
) -> int:
    """Run until SIGTERM / SIGINT, or until the launching process (or `parent_pid`) is gone."""
    import uvicorn

    from backend.generation import check_precision
    from backend.service import connections
    from backend.service.app import service_app
    from backend.service.state import ServiceState

    if parent_pid is not None and not _process_alive(parent_pid):
        raise ValueError(f"--parent-pid {parent_pid}: no such process")
    check_precision(precision, "--precision")
    limits = connections.raise_open_file_limit()
    connections.collapse_repeated_log_lines()
    sock = bind_loopback(host, port)
    token = secrets.token_urlsafe(32)
    state = ServiceState(bundle, libraries, batching=batching, precision=precision)
    app = service_app(state, token)
    protocol = connections.guarded_protocol(max_connections=connections.connection_cap(limits[0]))
    config = uvicorn.Config(
        app,
        log_level="warning",
        access_log=False,
        lifespan="off",
        http=protocol,
        timeout_graceful_shutdown=SHUTDOWN_GRACE_SECONDS,
    )
    server = uvicorn.Server(config)
    threading.Thread(target=state.load, name="load-models", daemon=True).start()
    threading.Thread(
        target=_watch_parent, args=(server, os.getppid(), parent_pid), name="watch-parent", daemon=True
    ).start()
    threading.Thread(
        target=_announce_when_started, args=(server, sock.getsockname()[1], token), name="announce", daemon=True
    ).start()
    server.run(sockets=[sock])
    return 0
