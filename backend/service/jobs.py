"""The service's background jobs, one registry for every kind: sequences and paths (keyed by a fresh
random id) and BVH folders being indexed (keyed by their library's name).

A registry refuses a new job with a 409 past its cap on running jobs, or while a job of the same key
still runs; keeps the most recent `max_kept` finished jobs (all of them without a cap) for their
results to be read; answers an unknown key with a 404; and cancels a job by setting its event and
waiting for its thread (the step in flight is finished first: a forward pass cannot be interrupted).
Each job runs on a daemon thread of its own, and whatever it raises ends in its state, never in the
service.
"""

from __future__ import annotations

import json
import secrets
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

from fastapi import HTTPException
from fastapi.exceptions import RequestValidationError


class BackgroundJob:
    """What every job has: its key, its status ("running", then "done", "failed" or "cancelled"),
    the error that failed it, its result once done, the event that cancels it and its thread."""

    def __init__(self, key: str):
        self.key = key
        self.status = "running"
        self.error: str | None = None
        self.result = None
        self.cancel = threading.Event()
        self.thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.status == "running"

    def run(
        self,
        work: Callable[[], object],
        cancelled: tuple[type[BaseException], ...],
        plain: tuple[type[BaseException], ...] = (),
    ) -> None:
        """Run `work` (on the job's thread) into the job's state: its return value is the result; an
        exception of `cancelled` cancels the job (and drops anything made); one of `plain` fails it
        with its message alone, any other with its type and message."""
        try:
            self.result = work()
            self.status = "done"
        except cancelled:
            self.status = "cancelled"
        except RequestValidationError as error:  # what the models cannot make of a valid request
            self.error, self.status = str(error.errors()[0]["msg"]), "failed"
        except HTTPException as error:
            self.error, self.status = str(error.detail), "failed"
        except plain as error:
            self.error, self.status = str(error), "failed"
        except Exception as error:  # noqa: BLE001 - reported through the job: the service stays up
            errors = getattr(error, "errors", None)
            self.error = str(errors()[0]["msg"]) if callable(errors) else f"{type(error).__name__}: {error}"
            self.status = "failed"
        if self.status == "cancelled":
            self.result = None


class ProgressJob(BackgroundJob):
    """A job that counts its steps (`done` of `total`) and, once done, carries its answer: its state
    is {id, status, done, total, error} and, with status "done", "result" (`result_json` of it)."""

    def __init__(self, key: str, total: int):
        super().__init__(key)
        self.done, self.total = 0, total

    def result_json(self) -> str:
        raise NotImplementedError

    def state_json(self) -> str:
        head = json.dumps(
            {"id": self.key, "status": self.status, "done": self.done, "total": self.total, "error": self.error}
        )
        if self.status != "done" or self.result is None:
            return head
        return head[:-1] + f',"result":{self.result_json()}}}'


J = TypeVar("J", bound=BackgroundJob)


def new_job_id() -> str:
    return secrets.token_hex(16)


class JobRegistry(Generic[J]):
    """The jobs of one kind. `unknown(key)` is the 404's detail, `busy(running)` the 409's past
    `max_running` running jobs, `key_busy(job)` the 409's while `job` runs under the key asked for."""

    def __init__(
        self,
        unknown: Callable[[str], str],
        *,
        max_running: int | None = None,
        busy: Callable[[int], str] | None = None,
        max_kept: int | None = None,
        key_busy: Callable[[J], str] | None = None,
    ):
        self.unknown, self.busy, self.key_busy = unknown, busy, key_busy
        self.max_running, self.max_kept = max_running, max_kept
        self._jobs: OrderedDict[str, J] = OrderedDict()
        self._lock = threading.Lock()

    def start(
        self,
        make: Callable[[str], J],
        target: Callable[[J], None],
        thread_name: Callable[[str], str],
        key: str | None = None,
    ) -> J:
        """Admit `make(key)` (key: a fresh id when None) and run `target(job)` on a thread named
        `thread_name(key)`; `make` may refuse the request itself (it runs under the registry's lock,
        after the caps)."""
        with self._lock:
            running = [job for job in self._jobs.values() if job.running]
            if self.max_running is not None and len(running) >= self.max_running:
                raise HTTPException(409, detail=self.busy(len(running)))
            key = new_job_id() if key is None else key
            same = self._jobs.get(key)
            if same is not None and same.running and self.key_busy is not None:
                raise HTTPException(409, detail=self.key_busy(same))
            job = make(key)
            self._jobs[key] = job
            if self.max_kept is not None:
                finished = [k for k, old in self._jobs.items() if not old.running]
                for k in finished[: max(0, len(self._jobs) - self.max_kept)]:
                    del self._jobs[k]
        job.thread = threading.Thread(target=target, args=(job,), name=thread_name(key), daemon=True)
        job.thread.start()
        return job

    def find(self, key: str) -> J | None:
        return self._jobs.get(key)

    def get(self, key: str) -> J:
        job = self._jobs.get(key)
        if job is None:
            raise HTTPException(404, detail=self.unknown(key))
        return job

    def running(self, key: str) -> bool:
        job = self._jobs.get(key)
        return job is not None and job.running

    def cancel(self, key: str, wait_seconds: float) -> J:
        """Cancel the job (404 when unknown) and wait up to `wait_seconds` for it to stop; a finished
        job stays as it was. Blocks: call it off the event loop."""
        job = self.get(key)
        job.cancel.set()
        if job.thread is not None:
            job.thread.join(wait_seconds)
        return job
