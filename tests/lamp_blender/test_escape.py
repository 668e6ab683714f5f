"""Esc and the modal operators' job (backend_operators._BackendOperator.modal), in the bpy module:
the modal handler is fed the events Blender would send. Esc drops the request whenever the operator
still owns its job: while the backend works, and once the answer is in but the next timer tick has
not applied it yet. Other events pass through; the sidebar is redrawn only when its line changes.
The same in a real Blender UI: tests/lamp_blender/test_ui_escape.py. Also: the backend server runs
below Blender's CPU priority, so a generation does not take the cores Blender draws and reads events with."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from types import SimpleNamespace

import pytest

pytest.importorskip("bpy", reason="the bpy module (Blender as a Python module) is not installed")

from lamp_blender import backend_operators, backend_process  # noqa: E402
from lamp_blender.jobs import Job, JobState  # noqa: E402
from lamp_blender.session import SESSION  # noqa: E402


class _Region:
    type = "UI"

    def __init__(self):
        self.redraws = 0

    def tag_redraw(self):
        self.redraws += 1


class _WindowManager:
    def __init__(self):
        self.removed = []

    def event_timer_remove(self, timer):
        self.removed.append(timer)


class _Probe(backend_operators._BackendOperator):
    """The operator's modal logic without a Blender operator around it."""

    def __init__(self, job: Job, applied: list):
        self.reports = []
        self._job, self._timer = job, "timer"
        self._prepared = backend_operators.Prepared(
            "Generating", lambda client: None, lambda context, result: applied.append(result) or "applied"
        )
        SESSION.job = job

    def report(self, kind, message):
        self.reports.append((sorted(kind)[0], message))


def _context():
    region = _Region()
    area = SimpleNamespace(type="VIEW_3D", regions=[region])
    return SimpleNamespace(window_manager=_WindowManager(), screen=SimpleNamespace(areas=[area])), region


def _event(type_, value="NOTHING"):
    return SimpleNamespace(type=type_, value=value)


def _waiting_job(release: threading.Event, result="answer") -> Job:
    def work(job):
        job.set_progress(0.3, "waiting for the answer")
        release.wait(30)
        return result

    return Job(work, "Generating").start()


@pytest.fixture(autouse=True)
def _no_job_left():
    yield
    SESSION.job = None


def test_esc_while_the_backend_works_cancels_and_applies_nothing(bpy):
    release, applied = threading.Event(), []
    job = _waiting_job(release)
    probe, (context, _) = _Probe(job, applied), _context()
    assert probe.modal(context, _event("TIMER")) == {"PASS_THROUGH"}
    assert probe.modal(context, _event("MOUSEMOVE")) == {"PASS_THROUGH"}
    assert probe.modal(context, _event("ESC", "RELEASE")) == {"PASS_THROUGH"}  # a press, not its release
    assert job.poll() is JobState.RUNNING
    assert probe.modal(context, _event("ESC", "PRESS")) == {"CANCELLED"}
    assert job.poll() is JobState.CANCELLED and not SESSION.busy
    assert probe.reports == [("WARNING", "Generating cancelled; nothing changed")]
    assert context.window_manager.removed == ["timer"]
    release.set()
    job.wait(10)
    assert applied == []  # the answer that came later is thrown away


def test_esc_after_the_answer_came_but_before_the_tick_applies_it_drops_it(bpy):
    release, applied = threading.Event(), []
    job = _waiting_job(release)
    probe, (context, _) = _Probe(job, applied), _context()
    release.set()
    assert job.wait(10) is JobState.DONE  # the worker is done; the next TIMER would apply the answer
    assert probe.modal(context, _event("ESC", "PRESS")) == {"CANCELLED"}
    assert applied == [] and probe.reports == [("WARNING", "Generating cancelled; nothing changed")]


def test_without_esc_the_answer_is_applied_at_the_next_tick(bpy):
    release, applied = threading.Event(), []
    job = _waiting_job(release)
    probe, (context, _) = _Probe(job, applied), _context()
    release.set()
    job.wait(10)
    assert probe.modal(context, _event("TIMER")) == {"FINISHED"}
    assert applied == ["answer"] and probe.reports == [("INFO", "applied")]


def test_the_sidebar_is_redrawn_only_when_its_line_changes(bpy):
    release, applied = threading.Event(), []
    job = _waiting_job(release)
    probe, (context, region) = _Probe(job, applied), _context()
    try:
        for _ in range(5):
            probe.modal(context, _event("TIMER"))
        assert region.redraws == 1  # the same stage within the same second
        job.set_progress(0.6, "decoding")
        probe.modal(context, _event("TIMER"))
        assert region.redraws == 2
    finally:
        release.set()
        job.wait(10)


def test_the_backend_is_started_below_blenders_priority(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "getpriority", lambda which, who: 0)
    monkeypatch.setattr(os, "setpriority", lambda which, who, value: calls.append((who, value)))
    backend_process._lower_priority(4242)
    assert calls == [(4242, backend_process.BACKEND_NICE)]
    monkeypatch.setattr(os, "getpriority", lambda which, who: 15)
    backend_process._lower_priority(4243)
    assert calls[-1] == (4243, 19)  # never past the lowest priority

    def refuse(which, who, value):
        raise PermissionError("not allowed")

    monkeypatch.setattr(os, "setpriority", refuse)
    backend_process._lower_priority(4244)  # best effort: no error


@pytest.mark.skipif(not hasattr(os, "getpriority"), reason="POSIX priorities")
def test_a_started_server_runs_at_a_lower_priority_than_its_parent(tiny_backend_files):
    from tests.lamp_blender.backend_helpers import backend_config

    process = backend_process.BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    try:
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, process.pid) == min(own + backend_process.BACKEND_NICE, 19)
        threads = os.listdir(f"/proc/{process.pid}/task") if os.path.isdir(f"/proc/{process.pid}/task") else []
        for thread in threads:  # torch's and uvicorn's threads inherit it
            try:
                niceness = os.getpriority(os.PRIO_PROCESS, int(thread))
            except ProcessLookupError:  # a thread that ended since the listing
                continue
            assert niceness == min(own + backend_process.BACKEND_NICE, 19), thread
        defaults = process.generation_defaults()
        assert defaults == process.client.health()["bundle"]["generation"]
    finally:
        process.stop()
    assert process.generation_defaults() is None  # nothing runs: not known


def test_a_child_of_a_priority_lowering_parent_is_not_raised_above_it():
    """The server never runs above the process that started it (it can only be made nicer)."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        backend_process._lower_priority(child.pid)
        assert os.getpriority(os.PRIO_PROCESS, child.pid) >= os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        child.kill()
        child.wait()
