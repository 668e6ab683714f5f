"""The backend process: start `<python> -m backend serve --port 0`, read its one JSON ready line,
wait until /v1/health says the models are loaded, restart it once if it crashes, stop it on
unregister and when Blender exits. No bpy here: the batch script and the tests use it as it is.

    process = BackendProcess(BackendConfig(python="/path/to/checkout/.venv/bin/python", bundle=...))
    result = process.call(lambda client: client.generate("a person walks"))
    process.stop()

The backend also stops by itself when Blender dies (`--parent-pid`: it watches this process), so a
crash of Blender leaves no server behind.
"""

from __future__ import annotations

import atexit
import collections
import json
import os
import queue
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from .client import NOT_RUNNING, BackendClient, BackendError, BackendUnreachable

Result = TypeVar("Result")

LOG_LINES = 40  # of the backend's output kept for error reports
# The server computes below Blender's priority: a generation on the CPU would otherwise take the cores
# Blender needs to draw and to handle events (Esc reached a warm generation only after it was done)
BACKEND_NICE = 10


@dataclass(frozen=True)
class BackendConfig:
    """How to start the backend. python: the interpreter of the environment with the backend (the
    checkout's .venv/bin/python); checkout: the folder holding the `backend` package (empty: derived
    from python, <checkout>/.venv/bin/python); bundle, library_root: empty for the backend's defaults."""

    python: str
    bundle: str = ""
    library_root: str = ""
    checkout: str = ""
    port: int = 0
    device: str = "auto"  # "cpu" hides CUDA from the backend; serve picks the device itself otherwise
    precision: str = "fp32"  # text-to-motion decoding: "fp32" or "bf16" (`serve --precision`)
    ready_timeout_s: float = 300.0


def venv_python(checkout: str | os.PathLike) -> Path:
    """The interpreter of `checkout`'s .venv: Scripts/python.exe on Windows, bin/python elsewhere."""
    venv = Path(checkout) / ".venv"
    return venv / "Scripts" / "python.exe" if os.name == "nt" else venv / "bin" / "python"


def checkout_from_python(python: str | os.PathLike) -> Path | None:
    """The checkout whose .venv holds `python` (<root>/.venv/bin/python), when it has the backend."""
    path = Path(python).absolute()
    for candidate in path.parents[:4]:
        if (candidate / "backend" / "__init__.py").is_file():
            return candidate
    return None


class BackendProcess:
    """One backend server process, started on demand and restarted at most once after a crash."""

    def __init__(self, config: BackendConfig, restarts: int = 1):
        self.config = config
        self._restarts_left = restarts
        self._lock = threading.RLock()
        self._process: subprocess.Popen | None = None
        self._client: BackendClient | None = None
        self._log: collections.deque[str] = collections.deque(maxlen=LOG_LINES)
        # stop() calls, numbered: a start asked for before a stop gives up at once instead of holding
        # the lock (and Blender's main thread, at unregister or exit) until the models have loaded,
        # and a stop asked for before a start leaves the server of that later start running
        self._stop_requests = 0
        self._counter_lock = threading.Lock()
        self._start_ticket = 0  # _stop_requests when the start in progress was asked for
        self._process_ticket = 0  # the same for the running process
        self._starting: subprocess.Popen | None = None
        self.last_report = ""  # a line for the UI about the last crash or restart
        self.bundle_info: dict = {}  # /v1/health's "bundle" (its generation defaults, ...) once loaded
        # /v1/health's "limits" once loaded (lamp_blender.limits.check_served); None from a backend older
        # than them, or before the models are loaded
        self.served_limits: dict | None = None

    # -- state ----------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None and self._client is not None

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def client(self) -> BackendClient:
        if not self.running:
            raise BackendUnreachable(NOT_RUNNING)
        return self._client

    def generation_defaults(self) -> dict | None:
        """{guidance, iterations, max_frames} the running server's bundle generates with when a request
        leaves them out; None before its models are loaded (or for a bundle without text-to-motion)."""
        if not self.running:
            return None
        defaults = self.bundle_info.get("generation")
        return defaults if isinstance(defaults, dict) else None

    def log_tail(self, lines: int = 5) -> str:
        return "\n".join(list(self._log)[-lines:])

    # -- lifecycle ------------------------------------------------------------------------------
    def command(self) -> tuple[list[str], dict, Path]:
        """(argv, environment, working folder) of the server process; BackendError if misconfigured."""
        config = self.config
        if not config.python:
            raise BackendError(f"{NOT_RUNNING} (set the backend Python interpreter there first)")
        python = Path(config.python).expanduser()
        if not python.is_file():
            raise BackendError(f"backend Python {python} does not exist: set it in the LaMP preferences")
        checkout = Path(config.checkout).expanduser() if config.checkout else checkout_from_python(python)
        if checkout is None or not (checkout / "backend" / "__init__.py").is_file():
            raise BackendError(
                f"no LaMP checkout (a folder with backend/) found for {python}: set the checkout "
                "folder in the LaMP preferences"
            )
        # the server also stops when this process (Blender) exits, even behind a launcher
        argv = [str(python), "-m", "backend", "serve", "--port", str(config.port), "--parent-pid", str(os.getpid())]
        if config.bundle:
            argv += ["--bundle", str(Path(config.bundle).expanduser())]
        if config.library_root:
            argv += ["--library-root", str(Path(config.library_root).expanduser())]
        if config.precision != "fp32":
            argv += ["--precision", config.precision]
        env = {k: v for k, v in os.environ.items() if k != "PYTHONHOME"}  # Blender's own Python home
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(checkout), os.environ.get("PYTHONPATH", "")) if p)
        if config.device == "cpu":
            env["CUDA_VISIBLE_DEVICES"] = ""
        return argv, env, checkout

    def start(self, _ticket: int | None = None) -> BackendClient:
        """Start the server (stopping a previous one) and wait until its models are loaded."""
        ticket = self._stop_requests if _ticket is None else _ticket
        with self._lock:
            self._stop_locked()
            self._start_ticket = ticket
            self._raise_if_stop_asked()  # a stop came while this start waited for the lock
            argv, env, checkout = self.command()
            self._log.clear()
            try:
                # utf-8 whatever the locale: a progress bar's block character must not kill the reader
                # threads (the pipes would fill and the server block)
                process = subprocess.Popen(
                    argv,
                    cwd=checkout,
                    env=env,
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    bufsize=1,
                    encoding="utf-8",
                    errors="replace",
                    **_below_normal_priority(),
                )
            except OSError as error:
                raise BackendError(f"cannot start the backend with {argv[0]}: {error}") from None
            _lower_priority(process.pid)
            self._process = self._starting = process
            self._process_ticket = ticket
            atexit.register(self.stop)
            ready: queue.Queue = queue.Queue()
            threading.Thread(
                target=self._read_stdout, args=(process, ready), daemon=True, name="lamp-backend-stdout"
            ).start()
            threading.Thread(target=self._read_stderr, args=(process,), daemon=True, name="lamp-backend-stderr").start()
            try:
                announced = self._wait_for_ready_line(process, ready)
                client = BackendClient(int(announced["port"]), str(announced["token"]))
                self._wait_until_loaded(process, client)
            except BaseException:
                self._stop_locked()
                raise
            finally:
                self._starting = None
            self._client = client
            return client

    def ensure_running(self, _ticket: int | None = None) -> BackendClient:
        """The client of a running backend, starting it on first use (and once after a crash)."""
        ticket = self._stop_requests if _ticket is None else _ticket
        with self._lock:
            if self.running:
                return self._client
            if self._process is not None:  # it was started and has exited since
                self._after_crash()
            return self.start(ticket)

    def stop(self) -> None:
        """Stop the server (SIGTERM, then SIGKILL after 10 s); a no-op when none runs. A start in
        progress on another thread is cut short first; a server started after this call was made
        (a later request won the lock) is left running."""
        with self._counter_lock:
            self._stop_requests += 1
            request = self._stop_requests
        starting = self._starting
        if starting is not None and self._start_ticket < request and starting.poll() is None:
            starting.terminate()  # its start() sees the exit (or the count) and lets the lock go
        with self._lock:
            if self._process is not None and self._process_ticket >= request:
                return
            self._stop_locked()

    def _stop_locked(self) -> None:
        with self._lock:
            process, self._process, self._client = self._process, None, None
            atexit.unregister(self.stop)
            if process is None:
                return
            if process.poll() is None:
                process.terminate()
                try:
                    process.wait(10)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(10)
            for stream in (process.stdout, process.stderr):
                if stream is not None:
                    stream.close()

    def call(self, request: Callable[[BackendClient], Result]) -> Result:
        """request(client) against a running backend. A backend that dies during the request is
        restarted (once) and reported as BackendError saying so."""
        ticket = self._stop_requests
        with self._lock:
            client = self.ensure_running(ticket)
            process = self._process
        try:
            return request(client)
        except BackendUnreachable:
            with self._lock:
                if self._process is not process:  # stopped (or replaced) on purpose while the request ran
                    raise BackendError("the backend was stopped while the request ran") from None
                if self._process is not None and not self._exited_soon(self._process):
                    raise
                message = self._after_crash()
                self.start(ticket)
            raise BackendError(f"{message}; it has been restarted: run the operation again") from None

    # -- internals ------------------------------------------------------------------------------
    @staticmethod
    def _exited_soon(process: subprocess.Popen, wait_s: float = 3.0) -> bool:
        """A broken connection arrives before the dead process is reaped: give it a moment."""
        try:
            process.wait(wait_s)
        except subprocess.TimeoutExpired:
            return False
        return True

    def _after_crash(self) -> str:
        """Note a crash of the started process; BackendError when no restart is left."""
        code = self._process.poll() if self._process is not None else None
        detail = self._log[-1] if self._log else ""
        message = f"the backend stopped (exit code {code}{': ' + detail if detail else ''})"
        self._stop_locked()
        if self._restarts_left <= 0:
            self.last_report = f"{message} again; {NOT_RUNNING}"
            raise BackendError(self.last_report)
        self._restarts_left -= 1
        self.last_report = message + "; restarted it"
        return message

    def _read_stdout(self, process: subprocess.Popen, ready: queue.Queue) -> None:
        announced = False
        for line in process.stdout:
            line = line.strip()
            if not announced and line.startswith("{"):
                try:
                    ready.put(json.loads(line))
                    announced = True
                    continue
                except ValueError:
                    pass
            if line:
                self._log.append(line)

    def _read_stderr(self, process: subprocess.Popen) -> None:
        for line in process.stderr:
            if line.strip():
                self._log.append(line.rstrip())

    def _wait_for_ready_line(self, process: subprocess.Popen, ready: queue.Queue) -> dict:
        deadline = time.monotonic() + self.config.ready_timeout_s
        while time.monotonic() < deadline:
            self._raise_if_stop_asked()
            try:
                announced = ready.get(timeout=0.1)
            except queue.Empty:
                if process.poll() is not None:
                    self._raise_if_stop_asked()  # it exited because stop() ended it
                    time.sleep(0.1)  # let the readers collect the last lines
                    raise BackendError(
                        f"the backend exited while starting (exit code {process.returncode}): "
                        f"{self.log_tail(1) or 'no output'}"
                    ) from None
                continue
            if isinstance(announced, dict) and "port" in announced and "token" in announced:
                return announced
            raise BackendError(f"the backend's ready line is not {{port, token}}: {announced}")
        raise BackendError(f"the backend did not report ready within {self.config.ready_timeout_s:.0f} s")

    def _raise_if_stop_asked(self) -> None:
        if self._stop_requests != self._start_ticket:
            raise BackendError("the backend start was cancelled (the backend was stopped)")

    def _wait_until_loaded(self, process: subprocess.Popen, client: BackendClient) -> None:
        deadline = time.monotonic() + self.config.ready_timeout_s
        while True:
            self._raise_if_stop_asked()
            if process.poll() is not None:
                self._raise_if_stop_asked()
                raise BackendError(
                    f"the backend exited while loading its models (exit code {process.returncode}): "
                    f"{self.log_tail(1) or 'no output'}"
                )
            try:
                health = client.health()
            except BackendUnreachable:
                health = {"status": "loading"}
            status = health.get("status")
            if status == "ready":
                bundle, served = health.get("bundle"), health.get("limits")
                self.bundle_info = bundle if isinstance(bundle, dict) else {}
                self.served_limits = served if isinstance(served, dict) else None
                return
            if status != "loading":
                raise BackendError(f"the backend could not load its models: {health.get('error', status)}")
            if time.monotonic() > deadline:
                raise BackendError(f"the backend did not load its models within {self.config.ready_timeout_s:.0f} s")
            time.sleep(0.1)


def _below_normal_priority() -> dict:
    """Popen arguments for a server below Blender's priority on Windows (POSIX: _lower_priority)."""
    flag = getattr(subprocess, "BELOW_NORMAL_PRIORITY_CLASS", None)
    return {"creationflags": flag} if os.name == "nt" and flag is not None else {}


def _lower_priority(pid: int) -> None:
    """BACKEND_NICE above this process's niceness for the new server, before it starts its threads
    (they inherit it); at most 19. Best effort: a refusal leaves it at Blender's priority."""
    if not hasattr(os, "setpriority"):
        return
    try:
        current = os.getpriority(os.PRIO_PROCESS, 0)
        os.setpriority(os.PRIO_PROCESS, pid, min(current + BACKEND_NICE, 19))
    except OSError:
        pass
