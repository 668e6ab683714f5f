"""POST /v1/path and its jobs, and /v1/generate's count hold, against a real `python -m backend serve`
subprocess on a tiny random full bundle (its motion is noise that travels at ~2.5 m/s: enough to be
warped onto a path; the tests check placement, lengths, errors and the job's life, not the gait)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from backend.count_hold import STANDING
from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_bundle, make_tiny_full_bundle
from tests.backend.test_sequence_service import Service, _joints


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_tiny_full_bundle(tmp_path_factory.mktemp("path-srv"))


@pytest.fixture(scope="module")
def service(bundle):
    service = Service(bundle)
    yield service
    service.stop()


@pytest.fixture(scope="module")
def engine(bundle, one_thread):
    engine = Engine(bundle, device="cpu", batching=False)
    yield engine
    engine.close()


def s_curve(points: int = 121) -> list:
    z = np.linspace(0.0, 8.0, points)
    return np.stack([1.5 * np.sin(2 * np.pi * z / 8.0), z], axis=-1).round(6).tolist()  # ground (x, z)


def test_a_path_is_followed_from_its_first_point_as_the_engine_follows_it(service, engine):
    from backend.follow_path import generate_path_follow
    from backend.motion.path_follow import path_deviation, path_length

    points = s_curve()
    status, body = service.call(
        "/v1/path", {"text": "a person walks", "points": points, "seed": 2, "joints_format": "base64"}
    )
    assert status == 200, body
    (sample,) = body["samples"]
    joints = _joints(sample)
    assert joints.shape == (body["frames"], 22, 3) and sample["seed"] == 2 and "fit" in sample
    assert body["fps"] == 20.0 and body["foot_lock"] is True and body["text"] == "a person walks"
    assert body["guidance"] == 4.0 and body["iterations"] == 4  # the bundle's defaults, said
    assert body["path_length"] == pytest.approx(path_length(points), rel=1e-6)
    assert body["reached_end"] is True and body["speed"] > 0.2
    assert body["seconds"] >= body["frames"] / 20.0
    assert np.linalg.norm(joints[0, 0, [0, 2]] - np.asarray(points[0])) < 0.15
    assert path_deviation(joints, points) < 0.1
    expected = generate_path_follow(engine, "a person walks", np.asarray(points), seed=2)
    np.testing.assert_allclose(joints, expected.joints, atol=1e-5)
    # Y-up points (y ignored) make the same motion; the list format carries it rounded to 0.01 mm
    up = [[x, 7.0, z] for x, z in points]
    status, listed = service.call("/v1/path", {"text": "a person walks", "points": up, "seed": 2})
    assert status == 200 and listed["joints_format"] == "list"
    np.testing.assert_allclose(np.asarray(listed["samples"][0]["joints"]), joints, atol=1e-5)


MANY = [[0.0, 0.001 * i] for i in range(4097)]
FAR = [[0.0, 0.0], [0.0, 600.0], [600.0, 600.0]]
BAD = [
    ({"points": s_curve()}, "text", "required"),
    ({"text": "a person walks"}, "points", "required"),
    ({"text": "a person walks", "points": [[0, 0]]}, "points", "give 2 to 4096 points; got 1"),
    ({"text": "a person walks", "points": MANY}, "points", "give 2 to 4096 points; got 4097"),
    ({"text": "a person walks", "points": [[0, 0], [1, 1, 1]]}, "points", "point 1 has 3 values"),
    ({"text": "a person walks", "points": [[0, 0, 0, 0], [1, 1, 1, 1]]}, "points", "point 0 has 4 values"),
    ({"text": "a person walks", "points": [[0, 0], "x"]}, "points", "point 1 is a string"),
    ({"text": "a person walks", "points": [[0, 0], [1, True]]}, "points", "point 1 holds true"),
    ({"text": "a person walks", "points": [[0, 0], [1, 2e4]]}, "points", "point 1 holds a coordinate beyond"),
    ({"text": "a person walks", "points": [[1, 1], [1, 1]]}, "points", "at least 2 distinct points"),
    ({"text": "a person walks", "points": FAR}, "points", "the path is 1200.0 m long; at most 1000 m"),
    ({"text": "a person walks", "points": "a circle"}, "points", "must be a list of points"),
    ({"text": "  ", "points": s_curve()}, "text", "must not be empty"),
    ({"text": "a person walks", "points": s_curve(), "seconds": 4}, "seconds", "extra"),
    ({"text": "a person walks", "points": s_curve(), "foot_lock": 1}, "foot_lock", "boolean"),
]


@pytest.mark.parametrize("body,field,words", BAD)
def test_bad_paths_are_422_naming_the_field(service, body, field, words):
    for path in ("/v1/path", "/v1/path/jobs"):
        status, answer = service.call(path, body)
        assert status == 422, (path, answer)
        assert answer["error"].startswith(f"{field}:") or f"; {field}:" in answer["error"], answer
        assert words.lower() in answer["error"].lower(), answer


def test_a_path_longer_than_300_s_of_the_prompts_motion_is_422_once_its_speed_is_known(service):
    status, answer = service.call("/v1/path", {"text": "a person walks", "points": [[0, 0], [0, 900]]})
    assert status == 422 and answer["error"].startswith("points: path: 900.0 m at "), answer
    assert "more than the 300 s a motion may last" in answer["error"]


def _wait(service, job_id: str, until=lambda state: state["status"] != "running", timeout: float = 300) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, state = service.call(f"/v1/path/jobs/{job_id}")
        assert status == 200, state
        if until(state):
            return state
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {state}")


def test_a_job_reports_progress_and_gives_the_motion(service):
    request = {"text": "a person walks", "points": s_curve(), "seed": 2, "joints_format": "base64"}
    status, state = service.call("/v1/path/jobs", request)
    assert status == 202 and state["status"] == "running" and len(state["id"]) == 32, state
    seen = [state["done"]]
    done = _wait(service, state["id"], until=lambda s: seen.append(s["done"]) or s["status"] != "running")
    assert done["status"] == "done" and done["error"] is None and done["done"] == done["total"] >= 2, done
    assert seen == sorted(seen)  # steps only go forward
    status, direct = service.call("/v1/path", request)
    assert done["result"]["frames"] == direct["frames"]
    np.testing.assert_allclose(_joints(done["result"]["samples"][0]), _joints(direct["samples"][0]), atol=1e-6)


def test_cancel_mid_path_stops_it_and_keeps_nothing(service):
    long = [[0.0, 0.0], [0.0, 300.0], [3.0, 300.0], [3.0, 0.0]]  # 603 m: ~260 s at the tiny bundle's speed
    status, state = service.call("/v1/path/jobs", {"text": "a person walks", "points": long})
    assert status == 202, state
    _wait(service, state["id"], until=lambda s: s["done"] >= 2)  # past the probe, generating
    status, cancelled = service.call(f"/v1/path/jobs/{state['id']}", method="DELETE")
    assert status == 200 and cancelled["status"] == "cancelled" and "result" not in cancelled, cancelled
    assert 2 <= cancelled["done"] < cancelled["total"]
    time.sleep(0.3)
    status, later = service.call(f"/v1/path/jobs/{state['id']}")
    assert later == cancelled  # it did stop
    status, answer = service.call(f"/v1/path/jobs/{'0' * 32}")
    assert status == 404 and answer["detail"].startswith("path: no job"), answer
    assert service.call("/v1/path/jobs/not-an-id")[0] == 422


def test_a_failed_job_says_why(service):
    status, state = service.call("/v1/path/jobs", {"text": "a person walks", "points": [[0, 0], [0, 900]]})
    assert status == 202, state
    failed = _wait(service, state["id"])
    assert failed["status"] == "failed" and "more than the 300 s a motion may last" in failed["error"], failed


def test_generate_holds_a_count_asked_for_longer_than_its_estimate(service, engine):
    estimate = engine.estimate_frames(["a person jumps twice"])[0]
    status, body = service.call(
        "/v1/generate",
        {"text": "a person jumps twice", "seconds": 9.0, "seed": 1, "samples": 2, "joints_format": "base64"},
    )
    assert status == 200, body
    hold = body["count_hold"]
    assert hold["held"] is True and hold["reason"].startswith("count: ") and hold["requested_seconds"] == 9.0
    assert hold["estimated_seconds"] == pytest.approx(estimate / 20)
    assert [(s["text"], s["start"], s["end"]) for s in hold["segments"]] == [
        ("a person jumps twice", 0, estimate),
        (STANDING, estimate, 180),
    ]
    assert body["frames"] == 180 and [s["seed"] for s in body["samples"]] == [1, 2]
    for sample in body["samples"]:
        assert _joints(sample).shape == (180, 22, 3) and isinstance(sample["match"], float)
    from backend.count_hold import generate_count_hold

    np.testing.assert_allclose(
        _joints(body["samples"][1]), generate_count_hold(engine, "a person jumps twice", 9.0, seed=2).joints, atol=1e-6
    )
    # a prompt without a count fills the time as before; no length: nothing to hold
    status, body = service.call("/v1/generate", {"text": "a person walks", "frames": 180})
    assert status == 200 and body["count_hold"]["held"] is False and body["frames"] == 180
    assert body["count_hold"]["reason"] == "no count or end: the prompt fills the time"
    status, body = service.call("/v1/generate", {"text": "a person jumps twice"})
    assert status == 200 and "count_hold" not in body and body["frames"] == estimate


def test_the_document_lists_the_path_operations_and_their_limits(service):
    status, document = service.call("/v1/openapi.json")
    assert status == 200
    for path in ("/v1/path", "/v1/path/jobs"):
        operation = document["paths"][path]["post"]
        assert {"401", "403", "409", "413", "422", "503"} <= set(operation["responses"]), (path, operation)
        assert operation["requestBody"]["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/PathRequest"
        }
    assert {"get", "delete"} <= set(document["paths"]["/v1/path/jobs/{job_id}"])
    schemas = document["components"]["schemas"]
    points = schemas["PathRequest"]["properties"]["points"]
    assert (points["minItems"], points["maxItems"]) == (2, 4096)
    assert (points["items"]["minItems"], points["items"]["maxItems"]) == (2, 3)
    assert "1000 m" in points["description"] and schemas["PathRequest"]["additionalProperties"] is False
    assert {"path_length", "speed", "seconds", "reached_end"} <= set(schemas["PathResponse"]["properties"])
    assert "count_hold" in schemas["GenerateResponse"]["properties"]
    assert set(schemas["CountHold"]["required"]) == {
        "held",
        "reason",
        "estimated_seconds",
        "requested_seconds",
        "segments",
    }


def test_a_bundle_without_t2m_is_409(tmp_path):
    service = Service(make_tiny_bundle(tmp_path))
    try:
        for path in ("/v1/path", "/v1/path/jobs"):
            status, answer = service.call(path, {"text": "a person walks", "points": s_curve()})
            assert status == 409 and answer["detail"].startswith("t2m:"), answer
    finally:
        service.stop()
