"""The backend process manager, the HTTP client and the job object against a real
`python -m backend serve` process (tiny bundle). No bpy: these run as Blender's add-on code would,
minus Blender. The backend is frozen with SIGSTOP where a test needs a request to be in flight, so
nothing depends on timing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from lamp_blender.backend_process import BackendConfig, BackendProcess, checkout_from_python
from lamp_blender.client import NOT_RUNNING, BackendClient, BackendError, BackendUnreachable, CaptioningUnavailable
from lamp_blender.jobs import Job, JobState
from tests.lamp_blender.backend_helpers import backend_config

pytest.importorskip("torch", reason="the backend needs torch")


def _poll_until_settled(job: Job, limit_s: float = 120.0) -> JobState:
    deadline = time.monotonic() + limit_s
    state = job.poll()
    while state is JobState.RUNNING and time.monotonic() < deadline:
        time.sleep(0.02)
        state = job.poll()
    return state


def _wait_gone(pid: int, limit_s: float = 30.0) -> bool:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie child of ours still answers kill(0): reap it
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return True
        except ChildProcessError:
            pass
        time.sleep(0.1)
    return False


def test_started_backend_is_healthy_and_generates(lamp_backend):
    client = lamp_backend.client
    health = client.health()
    assert health["status"] == "ready" and "clips" in health["libraries"]
    answer = client.generate("a person walks forward", seconds=2.0, seed=3, samples=2)
    assert answer["fps"] == 20 and answer["frames"] == 40
    assert [s["seed"] for s in answer["samples"]] == [3, 4]
    joints = np.asarray(answer["samples"][0]["joints"])
    assert joints.shape == (40, 22, 3) and np.all(np.isfinite(joints))
    again = client.generate("a person walks forward", seconds=2.0, seed=3, samples=2)
    assert np.array_equal(np.asarray(again["samples"][0]["joints"]), joints)  # the same request, the same motion
    # The client asks for base64 float32; the default list format (rounded to 0.01 mm) says the same motion.
    listed = client.request(
        "POST",
        "/generate",
        {"text": "a person walks forward", "seconds": 2.0, "seed": 3, "samples": 2, "joints_format": "list"},
    )
    for decoded, as_list in zip(answer["samples"], listed["samples"]):
        assert isinstance(decoded["joints"], np.ndarray) and decoded["joints"].dtype == np.float32
        assert np.allclose(decoded["joints"], np.asarray(as_list["joints"]), rtol=0, atol=5.01e-6)


def test_checkout_is_found_from_the_interpreter():
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    assert checkout_from_python(repo / ".venv" / "bin" / "python") == repo
    assert checkout_from_python("/usr/bin/python3") is None


def test_the_precision_preference_reaches_the_server_command():
    from pathlib import Path
    from types import SimpleNamespace

    from lamp_blender.session import config_from_preferences

    repo = Path(__file__).resolve().parents[2]
    preferences = SimpleNamespace(
        backend_python=sys.executable,
        checkout=str(repo),
        bundle="",
        library_root="",
        port=0,
        device="auto",
        precision="bf16",
    )
    config = config_from_preferences(preferences)
    assert config.precision == "bf16"
    argv, _, _ = BackendProcess(config).command()
    assert argv[argv.index("--precision") + 1] == "bf16"
    default_argv, _, _ = BackendProcess(BackendConfig(python=sys.executable, checkout=str(repo))).command()
    assert "--precision" not in default_argv


def test_client_errors_are_readable(lamp_backend, tmp_path):
    client = lamp_backend.client
    with pytest.raises(BackendError, match=r"text.*empty|must not be empty") as bad:
        client.generate("   ")
    assert bad.value.status == 422
    with pytest.raises(BackendError, match="refused the token"):
        BackendClient(client.port, "wrong").health()
    with pytest.raises(BackendError, match="no library named"):
        client.search("nowhere", text="walk")
    with pytest.raises(CaptioningUnavailable, match="no captioning stage") as no_m2t:  # the tiny bundle has no m2t
        client.caption(np.zeros((8, 22, 3)))
    assert no_m2t.value.status in (404, 409)
    # a port nobody listens on: the one a just-closed socket had
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        free_port = probe.getsockname()[1]
    with pytest.raises(BackendUnreachable, match=NOT_RUNNING):
        BackendClient(free_port, "x").health()


def test_job_poll_loop_finishes_with_the_result(lamp_backend):
    job = Job(lambda job: lamp_backend.call(lambda c: c.generate("a person jumps", frames=24, seed=1)), "gen").start()
    states = {job.poll()}
    assert _poll_until_settled(job) is JobState.DONE
    states.add(job.poll())
    assert states <= {JobState.RUNNING, JobState.DONE}
    assert len(job.result["samples"][0]["joints"]) == 24 and job.progress == 1.0 and job.error is None


def test_job_cancel_while_the_backend_is_busy_drops_the_result(lamp_backend):
    pid = lamp_backend.pid
    os.kill(pid, signal.SIGSTOP)  # the request stays in flight until SIGCONT
    try:
        job = Job(lambda job: lamp_backend.call(lambda c: c.generate("a person waves", frames=24)), "gen").start()
        assert job.poll() is JobState.RUNNING
        assert job.cancel() is True
        assert job.poll() is JobState.CANCELLED
        assert job.cancel() is False
    finally:
        os.kill(pid, signal.SIGCONT)
    assert job.wait(60) is JobState.CANCELLED and not job.worker_alive
    assert job.result is None  # the answer arrived and was thrown away
    assert lamp_backend.running and lamp_backend.pid == pid


def test_backend_dying_mid_request_fails_the_job_restarts_once_then_gives_up(tiny_backend_files):
    process = BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    first_pid = process.pid
    try:
        os.kill(first_pid, signal.SIGSTOP)
        job = Job(lambda job: process.call(lambda c: c.generate("a person runs", frames=24)), "gen").start()
        assert job.poll() is JobState.RUNNING
        os.kill(first_pid, signal.SIGKILL)
        assert _poll_until_settled(job) is JobState.FAILED
        message = str(job.error)
        assert isinstance(job.error, BackendError) and "exit code -9" in message and "restarted" in message
        assert process.running and process.pid != first_pid  # restarted once
        assert process.call(lambda c: c.health())["status"] == "ready"

        os.kill(process.pid, signal.SIGKILL)
        assert _wait_gone(process.pid)
        with pytest.raises(BackendError, match=f"again; {NOT_RUNNING}"):
            process.call(lambda c: c.health())  # no second restart
        assert not process.running
    finally:
        process.stop()


def test_bad_configurations_are_reported(tmp_path):
    with pytest.raises(BackendError, match=NOT_RUNNING):
        BackendProcess(BackendConfig(python="")).ensure_running()
    with pytest.raises(BackendError, match="does not exist"):
        BackendProcess(BackendConfig(python=str(tmp_path / "nope" / "python"))).start()
    with pytest.raises(BackendError, match="no LaMP checkout"):
        BackendProcess(BackendConfig(python="/bin/sh")).start()


def test_a_missing_bundle_is_reported_and_the_server_stopped(tmp_path, tiny_backend_files):
    process = BackendProcess(backend_config(tmp_path / "no_bundle", tiny_backend_files[1]))
    with pytest.raises(BackendError, match="could not load its models") as error:
        process.start()
    assert "no_bundle" in str(error.value)
    assert not process.running and process.pid is None


def test_backend_stops_with_its_parent(tiny_backend_files, tmp_path):
    """A Blender that dies (here: a Python process killed with SIGKILL) takes the backend with it."""
    config = backend_config(*tiny_backend_files)
    script = tmp_path / "parent.py"
    script.write_text(
        textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {config.checkout!r})
        from lamp_blender.backend_process import BackendConfig, BackendProcess
        process = BackendProcess(BackendConfig(python={config.python!r}, bundle={config.bundle!r},
                                               checkout={config.checkout!r}))
        process.start()
        print(process.pid, flush=True)
        time.sleep(600)
    """)
    )
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        backend_pid = int(parent.stdout.readline())
        os.kill(backend_pid, 0)  # running
    finally:
        parent.kill()
        parent.wait()
    assert _wait_gone(backend_pid), "the backend outlived its parent"


def test_stop_ends_the_process(tiny_backend_files):
    process = BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    pid = process.pid
    process.stop()
    assert not process.running and _wait_gone(pid)
    process.stop()  # twice is fine


def test_stopping_the_backend_during_a_request_does_not_start_another(tiny_backend_files):
    """Stop Backend (or disabling the add-on) while a request runs: the request fails, saying so,
    and no new server is started behind the session's back."""
    import threading

    process = BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    pid = process.pid
    os.kill(pid, signal.SIGSTOP)  # the request stays in flight
    job = Job(lambda job: process.call(lambda c: c.generate("a person runs", frames=24)), "gen").start()
    time.sleep(0.5)
    stopper = threading.Thread(target=process.stop)  # frozen, it ignores the SIGTERM: killed after 10 s
    stopper.start()
    stopper.join(30)
    assert _poll_until_settled(job) is JobState.FAILED
    assert "stopped while the request ran" in str(job.error), job.error
    assert process.pid is None and not process.running and _wait_gone(pid)


def _fake_checkout(root, main: str):
    """A checkout whose `python -m backend` runs `main` instead of the service."""
    (root / "backend").mkdir(parents=True)
    (root / "backend" / "__init__.py").write_text("")
    (root / "backend" / "__main__.py").write_text(textwrap.dedent(main))
    return BackendConfig(python=sys.executable, checkout=str(root), ready_timeout_s=120.0)


def test_stop_cuts_a_start_short_instead_of_waiting_for_it(tmp_path):
    import threading

    process = BackendProcess(_fake_checkout(tmp_path, "import time\ntime.sleep(600)\n"))  # never ready
    failure = []
    starter = threading.Thread(target=lambda: failure.append(pytest.raises(BackendError, process.start)))
    starter.start()
    while process.pid is None:
        time.sleep(0.02)
    pid = process.pid
    began = time.monotonic()
    process.stop()
    assert time.monotonic() - began < 15  # not the 120 s of the ready timeout
    starter.join(15)
    assert not starter.is_alive() and "cancelled" in str(failure[0].value)
    assert _wait_gone(pid) and not process.running


def test_output_that_is_not_utf8_does_not_hang_the_start(tmp_path):
    """Undecodable bytes (a progress bar under another locale) must not kill the pipe readers: the
    start then sees the exit and its last line instead of filling the pipe and timing out."""
    process = BackendProcess(
        _fake_checkout(
            tmp_path,
            """
        import sys
        for _ in range(2000):  # ~1 MB: far more than a pipe holds
            sys.stderr.buffer.write(b"loading \\xff\\xfe \\xe2\\x96\\x88" + b"." * 500 + b"\\n")
        sys.stderr.buffer.write(b"gave up\\n")
        sys.exit(3)
    """,
        )
    )
    with pytest.raises(BackendError, match="exit code 3.*gave up"):
        process.start()


def test_requests_never_go_through_a_proxy(lamp_backend, monkeypatch):
    """An http_proxy in the environment (a corporate network) must not see the local requests and
    their token: here it points at a port where nothing listens, and the backend still answers."""
    for name in ("http_proxy", "HTTP_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.setenv(name, "http://127.0.0.1:9")
    for name in ("no_proxy", "NO_PROXY"):
        monkeypatch.delenv(name, raising=False)
    client = lamp_backend.client
    fresh = BackendClient(client.port, client.token)
    assert fresh.health()["status"] == "ready"


def test_a_jobs_cancel_hook_runs_once_and_only_for_a_running_job():
    import threading

    release, hooked = threading.Event(), []
    job = Job(lambda job: release.wait(10), "start", on_cancel=lambda: hooked.append(True)).start()
    assert job.cancel() is True and hooked == [True]
    assert job.cancel() is False and hooked == [True]
    release.set()
    finished = Job(lambda job: 1, "done", on_cancel=lambda: hooked.append(True)).start()
    finished.wait(10)
    assert finished.cancel() is False and hooked == [True]


def test_a_stop_asked_while_a_start_waits_for_the_lock_cancels_that_start(tmp_path):
    """The stop comes before the start has even taken the lock (another request held it): the
    start gives up at once instead of launching a server and holding the lock until its ready
    timeout."""
    import threading

    process = BackendProcess(_fake_checkout(tmp_path, "import time\ntime.sleep(600)\n"))  # never ready
    failure = []
    with process._lock:  # a request holds it
        starter = threading.Thread(target=lambda: failure.append(pytest.raises(BackendError, process.start)))
        starter.start()
        time.sleep(0.2)  # the start has read its ticket and waits for the lock
        stopper = threading.Thread(target=process.stop)
        stopper.start()
        time.sleep(0.2)
    began = time.monotonic()
    starter.join(15)
    stopper.join(15)
    assert not starter.is_alive() and not stopper.is_alive() and time.monotonic() - began < 15
    assert "cancelled" in str(failure[0].value) and process.pid is None
