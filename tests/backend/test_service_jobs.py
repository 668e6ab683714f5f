"""The service's one background-job registry (backend.service.jobs), without a service: the cap on
running jobs, one running job per key, the most recent finished jobs kept, 404 for an unknown key,
cancel, and what a job's work raising ends as in its state."""

from __future__ import annotations

import threading

import pytest
from fastapi import HTTPException
from fastapi.exceptions import RequestValidationError

from backend.service.jobs import BackgroundJob, JobRegistry, ProgressJob


class Cancelled(Exception):
    pass


class Held(ProgressJob):
    """A job whose work waits for `release` (or its cancel) before it finishes."""

    def __init__(self, key: str):
        super().__init__(key, total=1)
        self.release = threading.Event()

    def work(self) -> str:
        while not self.release.wait(0.01):
            if self.cancel.is_set():
                raise Cancelled()
        self.done = 1
        return "made"

    def result_json(self) -> str:
        return f'"{self.result}"'


def registry(**limits) -> JobRegistry[Held]:
    return JobRegistry(
        unknown=lambda key: f"no job {key!r}",
        busy=lambda running: f"{running} running",
        key_busy=lambda job: f"{job.key!r} runs",
        **limits,
    )


def start(jobs: JobRegistry[Held], key: str | None = None) -> Held:
    return jobs.start(Held, lambda job: job.run(job.work, cancelled=(Cancelled,)), lambda key: f"test-{key}", key=key)


def finish(job: Held) -> None:
    job.release.set()
    job.thread.join(5)
    assert job.status == "done"


def test_the_cap_on_running_jobs_is_a_409_and_finished_jobs_free_their_slot():
    jobs = registry(max_running=2)
    first, second = start(jobs), start(jobs)
    assert len(first.key) == 32 and first.key != second.key  # fresh ids
    with pytest.raises(HTTPException) as refused:
        start(jobs)
    assert (refused.value.status_code, refused.value.detail) == (409, "2 running")
    finish(first)
    finish(start(jobs))
    finish(second)


def test_only_the_most_recent_finished_jobs_are_kept_and_an_unknown_one_is_a_404():
    jobs = registry(max_kept=2)
    made = [start(jobs) for _ in range(3)]
    for job in made:
        finish(job)
    start(jobs).release.set()  # admitting a fourth drops the oldest finished ones past the cap
    with pytest.raises(HTTPException) as unknown:
        jobs.get(made[0].key)
    assert (unknown.value.status_code, unknown.value.detail) == (404, f"no job {made[0].key!r}")
    assert jobs.find(made[0].key) is None and jobs.get(made[2].key) is made[2]


def test_a_key_runs_one_job_at_a_time_and_every_finished_one_is_kept_without_a_cap():
    jobs = registry()
    job = start(jobs, key="clips")
    assert jobs.running("clips") and not jobs.running("other")
    with pytest.raises(HTTPException) as refused:
        start(jobs, key="clips")
    assert (refused.value.status_code, refused.value.detail) == (409, "'clips' runs")
    finish(job)
    again = start(jobs, key="clips")
    assert jobs.get("clips") is again
    finish(again)


def test_a_refused_job_is_not_kept():
    jobs = registry()

    def refuse(key):
        raise RequestValidationError([{"loc": ("body", "folder"), "msg": "not a folder", "type": "value_error"}])

    with pytest.raises(RequestValidationError):
        jobs.start(refuse, lambda job: None, lambda key: key, key="clips")
    assert jobs.find("clips") is None


def test_cancel_stops_a_job_and_keeps_nothing_and_leaves_a_finished_one_as_it_was():
    jobs = registry()
    job = start(jobs)
    assert jobs.cancel(job.key, 5) is job
    assert (job.status, job.result) == ("cancelled", None)
    assert job.state_json() == f'{{"id": "{job.key}", "status": "cancelled", "done": 0, "total": 1, "error": null}}'
    done = start(jobs)
    finish(done)
    assert jobs.cancel(done.key, 5).status == "done"
    assert done.state_json().endswith(', "error": null,"result":"made"}')
    with pytest.raises(HTTPException) as unknown:
        jobs.cancel("gone", 5)
    assert unknown.value.status_code == 404


@pytest.mark.parametrize(
    "error, plain, expected",
    [
        (HTTPException(409, detail="t2m: no stage"), (), "t2m: no stage"),
        (
            RequestValidationError([{"loc": ("body", "text"), "msg": "does not travel", "type": "x"}]),
            (),
            "does not travel",
        ),
        (OSError("disk full"), (OSError,), "disk full"),
        (OSError("disk full"), (), "OSError: disk full"),
    ],
)
def test_what_the_work_raises_fails_the_job_with_its_message(error, plain, expected):
    job = BackgroundJob("k")

    def work():
        raise error

    job.run(work, cancelled=(Cancelled,), plain=plain)
    assert (job.status, job.error, job.result) == ("failed", expected, None)
