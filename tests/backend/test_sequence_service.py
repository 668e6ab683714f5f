"""POST /v1/sequence and its jobs, against a real `python -m backend serve` subprocess on a tiny random
full bundle (the motions are noise: the tests check lengths, placement, errors and the job's life)."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_bundle, make_tiny_full_bundle

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
LONG = [{"text": "a person walks forward", "seconds": 4.6}] * 64  # 294.4 s: seconds of work on a CPU


class Service:
    def __init__(self, bundle: Path):
        self.process = subprocess.Popen(
            [sys.executable, "-m", "backend", "serve", "--bundle", str(bundle)],
            cwd=REPO,
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = self.process.stdout.readline()
        if not line:
            self.process.kill()
            raise AssertionError(f"no ready line; stderr: {self.process.stderr.read()}")
        ready = json.loads(line)
        self.base, self.token = f"http://127.0.0.1:{ready['port']}", ready["token"]
        for _ in range(600):
            status, body = self.call("/v1/health")
            if body.get("status") != "loading":
                break
            time.sleep(0.1)
        assert body["status"] == "ready", body

    def call(self, path: str, body=None, method: str | None = None, token: str | None = "default"):
        token = self.token if token == "default" else token
        headers = {"Content-Type": "application/json", **({"Authorization": f"Bearer {token}"} if token else {})}
        request = urllib.request.Request(
            self.base + path, data=None if body is None else json.dumps(body).encode(), headers=headers, method=method
        )
        try:
            with urllib.request.urlopen(request, timeout=300) as response:
                return response.status, json.loads(response.read())
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read())

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(30)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_tiny_full_bundle(tmp_path_factory.mktemp("seq-srv"))


@pytest.fixture(scope="module")
def service(bundle):
    service = Service(bundle)
    yield service
    service.stop()


def _joints(sample: dict) -> np.ndarray:
    if isinstance(sample["joints"], str):
        return np.frombuffer(base64.b64decode(sample["joints"]), dtype="<f4").reshape(sample["shape"])
    return np.asarray(sample["joints"])


SEGMENTS = [
    {"text": "a person walks forward", "seconds": 2.0},
    {"text": "a person waves", "seconds": 1.55},
    {"text": "a person walks in a circle", "seconds": 12.0},
]


def test_a_sequence_is_one_motion_of_the_summed_length_as_the_engine_makes_it(service, bundle):
    from backend.sequence import generate_sequence

    status, body = service.call("/v1/sequence", {"segments": SEGMENTS, "seed": 3, "joints_format": "base64"})
    assert status == 200, body
    assert body["fps"] == 20.0 and body["frames"] == 311 and body["foot_lock"] is True  # 15.55 s at 20 fps
    assert body["guidance"] == 4.0 and body["iterations"] == 4  # the bundle's defaults, said
    assert [(s["text"], s["seconds"], s["start"], s["end"]) for s in body["segments"]] == [
        ("a person walks forward", 2.0, 0, 40),
        ("a person waves", 1.55, 40, 71),
        ("a person walks in a circle", 12.0, 71, 311),
    ]
    (sample,) = body["samples"]
    joints = _joints(sample)
    assert sample["seed"] == 3 and joints.shape == (311, 22, 3) and np.isfinite(joints).all()
    assert set(sample["fit"]) == {"hand_median", "hand_p95", "foot_median", "foot_p95", "unreachable_fraction"}
    expected = generate_sequence(
        Engine(bundle, device="cpu", batching=False), [(s["text"], s["seconds"]) for s in SEGMENTS], seed=3
    )
    np.testing.assert_allclose(joints, expected.joints, atol=1e-4)
    # the list format carries the same motion, rounded to 0.01 mm
    status, listed = service.call("/v1/sequence", {"segments": SEGMENTS, "seed": 3, "foot_lock": False})
    assert status == 200 and listed["foot_lock"] is False and listed["joints_format"] == "list"
    assert np.asarray(listed["samples"][0]["joints"]).shape == (311, 22, 3)


BAD = [
    ({}, "segments", "required"),
    ({"segments": []}, "segments", "at least 1"),
    ({"segments": [{"text": "a person walks", "seconds": 1.0}] * 65}, "segments", "at most 64"),
    (
        {"segments": [{"text": "a person walks", "seconds": 9.8}] * 31},
        "segments",
        "303.8 s in all; a sequence lasts at most 300 s",
    ),
    ({"segments": SEGMENTS + [{"text": "  ", "seconds": 2.0}]}, "segments", "segment 3 text: must not be empty"),
    (
        {"segments": [SEGMENTS[0], {"text": "waves", "seconds": 0.2}]},
        "segments",
        "segment 1 seconds: input should be greater than or equal to 0.4",
    ),
    (
        {"segments": [SEGMENTS[0], {"text": "waves", "seconds": "2"}]},
        "segments",
        "segment 1 seconds: input should be a valid number",
    ),
    ({"segments": [{"text": "waves"}]}, "segments", "segment 0 seconds: field required"),
    ({"segments": [{"text": "x" * 301, "seconds": 2}]}, "segments", "segment 0 text: at most 300 characters"),
    ({"segments": "walk then wave"}, "segments", "valid list"),
    ({"segments": SEGMENTS, "seed": -1}, "seed", "greater"),
    ({"segments": SEGMENTS, "foot_lock": 1}, "foot_lock", "boolean"),
    ({"segments": SEGMENTS, "text": "a person walks"}, "text", "extra"),
]


@pytest.mark.parametrize("body,field,words", BAD)
def test_bad_sequences_are_422_naming_the_field_and_the_segment(service, body, field, words):
    for path in ("/v1/sequence", "/v1/sequence/jobs"):
        status, answer = service.call(path, body)
        assert status == 422, (path, answer)
        assert answer["error"].startswith(f"{field}:") or f"; {field}:" in answer["error"], answer
        assert words.lower() in answer["error"].lower(), answer


def test_the_token_is_required(service):
    for token in (None, "wrong"):
        assert service.call("/v1/sequence", {"segments": SEGMENTS}, token=token)[0] == 401
        assert service.call("/v1/sequence/jobs", {"segments": SEGMENTS}, token=token)[0] == 401


def _wait(service, job_id: str, until=lambda state: state["status"] != "running", timeout: float = 300) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, state = service.call(f"/v1/sequence/jobs/{job_id}")
        assert status == 200, state
        if until(state):
            return state
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {state}")


def test_a_job_reports_progress_and_gives_the_sequence(service):
    request = {"segments": SEGMENTS, "seed": 3, "joints_format": "base64"}
    status, state = service.call("/v1/sequence/jobs", request)
    assert status == 202, state
    assert state["status"] == "running" and state["total"] == 3 and 0 <= state["done"] <= 3 and len(state["id"]) == 32
    done = _wait(service, state["id"])
    assert done["status"] == "done" and done["done"] == 3 and done["error"] is None, done
    status, direct = service.call("/v1/sequence", request)
    assert done["result"]["segments"] == direct["segments"] and done["result"]["frames"] == 311
    np.testing.assert_allclose(_joints(done["result"]["samples"][0]), _joints(direct["samples"][0]), atol=1e-5)


def test_cancel_mid_sequence_stops_it_and_keeps_nothing(service):
    status, state = service.call("/v1/sequence/jobs", {"segments": LONG})
    assert status == 202, state
    _wait(service, state["id"], until=lambda s: s["done"] >= 2)  # under way
    status, cancelled = service.call(f"/v1/sequence/jobs/{state['id']}", method="DELETE")
    assert status == 200 and cancelled["status"] == "cancelled", cancelled
    assert 2 <= cancelled["done"] < 64 and "result" not in cancelled
    time.sleep(0.3)
    status, later = service.call(f"/v1/sequence/jobs/{state['id']}")
    assert later["status"] == "cancelled" and later["done"] == cancelled["done"]  # it did stop
    # cancelling a finished job changes nothing
    status, again = service.call(f"/v1/sequence/jobs/{state['id']}", method="DELETE")
    assert status == 200 and again == later


def test_at_most_two_sequences_run_at_once_and_unknown_jobs_are_404(service):
    started = [service.call("/v1/sequence/jobs", {"segments": LONG, "seed": i}) for i in range(2)]
    try:
        assert [status for status, _ in started] == [202, 202], started
        status, answer = service.call("/v1/sequence/jobs", {"segments": SEGMENTS})
        assert status == 409 and "2 sequences are being made already" in answer["detail"], answer
    finally:
        for _, state in started:
            service.call(f"/v1/sequence/jobs/{state['id']}", method="DELETE")
    status, state = service.call("/v1/sequence/jobs", {"segments": SEGMENTS})
    assert status == 202  # room again once they stopped
    _wait(service, state["id"])
    status, answer = service.call(f"/v1/sequence/jobs/{'0' * 32}")
    assert status == 404 and answer["detail"].startswith("sequence: no job"), answer
    assert service.call("/v1/sequence/jobs/not-an-id")[0] == 422
    assert service.call(f"/v1/sequence/jobs/{'0' * 32}", method="DELETE")[0] == 404


def test_the_document_lists_the_sequence_operations_and_their_limits(service):
    status, document = service.call("/v1/openapi.json")
    assert status == 200
    for path, method in (("/v1/sequence", "post"), ("/v1/sequence/jobs", "post")):
        operation = document["paths"][path][method]
        assert {"401", "403", "409", "413", "422", "503"} <= set(operation["responses"]), (path, operation)
        assert operation["requestBody"]["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/SequenceRequest"
        }
    assert {"get", "delete"} <= set(document["paths"]["/v1/sequence/jobs/{job_id}"])
    schemas = document["components"]["schemas"]
    segments = schemas["SequenceRequest"]["properties"]["segments"]
    assert (segments["minItems"], segments["maxItems"]) == (1, 64) and "300 s in all" in segments["description"]
    segment = schemas["SequenceSegment"]["properties"]
    assert (segment["seconds"]["minimum"], segment["seconds"]["maximum"]) == (0.4, 300.0)
    assert (segment["text"]["minLength"], segment["text"]["maxLength"]) == (1, 300)
    assert schemas["SequenceSegment"]["additionalProperties"] is False
    assert "segments" in schemas["SequenceResponse"]["properties"]


def test_a_bundle_without_t2m_is_409(tmp_path):
    service = Service(make_tiny_bundle(tmp_path))
    try:
        for path in ("/v1/sequence", "/v1/sequence/jobs"):
            status, answer = service.call(path, {"segments": SEGMENTS})
            assert status == 409 and answer["detail"].startswith("t2m:"), answer
    finally:
        service.stop()
