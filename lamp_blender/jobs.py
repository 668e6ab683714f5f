"""Long backend requests as jobs: the work runs on a worker thread, the caller polls.

    job = Job(lambda job: process.call(lambda c: c.generate(text)), label="Generating").start()
    while job.poll() is JobState.RUNNING:     # the UI: a timer calls poll() and redraws the panel
        ...
    job.result                                 # then applied on the main thread (bpy is not thread-safe)

Under `blender -b` and in tests the operator blocks with `job.wait()`. Cancelling marks the job
cancelled at once and its result is thrown away when it arrives: an HTTP request cannot be
interrupted, but nothing of it ever reaches the file. The work must not touch bpy.
"""

from __future__ import annotations

import enum
import threading
import time
from typing import Any, Callable


class JobState(enum.Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class Job:
    """work(job) -> result, on a daemon thread. work may call job.set_progress and check
    job.cancelled between its steps."""

    def __init__(self, work: Callable[["Job"], Any], label: str = "LaMP", on_cancel: Callable[[], None] | None = None):
        self.label = label
        self._work = work
        self._on_cancel = on_cancel  # for work that can be cut short (a starting server), not a request
        self._thread = threading.Thread(target=self._run, name=f"lamp-job-{label}", daemon=True)
        self._lock = threading.Lock()
        self._finished = threading.Event()
        self._cancelled = threading.Event()
        self._state = JobState.RUNNING
        self._progress = 0.0
        self._message = "waiting"
        self._started = 0.0
        self.result: Any = None
        self.error: BaseException | None = None

    def start(self) -> "Job":
        self._started = time.monotonic()
        self._thread.start()
        return self

    # -- the worker side ------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            result = self._work(self)
        except BaseException as error:  # reported to the user through poll() / error
            with self._lock:
                if self._state is JobState.RUNNING:
                    self.error, self._state = error, JobState.FAILED
        else:
            with self._lock:
                if self._state is JobState.RUNNING:
                    self.result, self._state, self._progress = result, JobState.DONE, 1.0
        finally:
            self._finished.set()

    def set_progress(self, fraction: float, message: str) -> None:
        with self._lock:
            self._progress = min(max(float(fraction), 0.0), 1.0)
            self._message = message

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    # -- the caller side ------------------------------------------------------------------------
    def poll(self) -> JobState:
        with self._lock:
            return self._state

    def cancel(self) -> bool:
        """Cancel a running job (True), or do nothing to a finished one (False)."""
        with self._lock:
            if self._state is not JobState.RUNNING:
                return False
            self._state = JobState.CANCELLED
            self._cancelled.set()
        if self._on_cancel is not None:
            self._on_cancel()
        return True

    def wait(self, timeout: float | None = None) -> JobState:
        """Block until the work returns (or `timeout` passes); the state then."""
        self._finished.wait(timeout)
        return self.poll()

    @property
    def progress(self) -> float:
        """0..1: the work's own estimate of how far it is."""
        with self._lock:
            return self._progress

    @property
    def message(self) -> str:
        with self._lock:
            return self._message

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self._started if self._started else 0.0

    @property
    def worker_alive(self) -> bool:
        return self._thread.is_alive()

    def status_line(self) -> str:
        state = self.poll()
        if state is JobState.RUNNING:
            return f"{self.label}: {self.message} ({self.elapsed:.0f} s)"
        if state is JobState.FAILED:
            return f"{self.label} failed: {self.error}"
        return f"{self.label}: {state.value}"
