"""The HTTP service, tested against a real `python -m backend serve` subprocess with urllib."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from backend.library import build_from_humanml3d
from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_bundle, write_tiny_humanml3d

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE"}


def _launch(args: list[str]) -> tuple[subprocess.Popen, dict]:
    process = subprocess.Popen(
        [sys.executable, "-m", "backend", "serve", *args],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = process.stdout.readline()
    if not line:
        process.kill()
        raise AssertionError(f"no ready line; stderr: {process.stderr.read()}")
    return process, json.loads(line)


class Client:
    def __init__(self, port: int, token: str):
        self.base, self.token = f"http://127.0.0.1:{port}", token

    def call(self, path: str, body=None, raw: bytes | None = None, token: str | None = "default"):
        token = self.token if token == "default" else token
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        headers = {"Content-Type": "application/json"}
        if token is not None:
            headers["Authorization"] = f"Bearer {token}"
        request = urllib.request.Request(self.base + path, data=data, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=60) as response:
                return response.status, json.loads(response.read())
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read())


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("srv")
    bundle = make_tiny_bundle(root)
    engine = Engine(bundle)
    data = write_tiny_humanml3d(root / "data", count=6)
    build_from_humanml3d(data, root / "libraries" / "clips", engine)
    process, ready = _launch(["--bundle", str(bundle), "--library-root", str(root / "libraries")])
    client = Client(ready["port"], ready["token"])
    for _ in range(300):
        status, body = client.call("/v1/health")
        if body.get("status") != "loading":
            break
        time.sleep(0.1)
    assert body["status"] == "ready", body
    yield client, engine, data
    process.terminate()
    process.wait(30)


def _joints(frames: int = 30, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    joints = np.cumsum(rng.normal(0, 0.01, size=(frames, 22, 3)), axis=0) + np.linspace(0, 1.5, 22)[None, :, None]
    return joints.tolist()


def test_ready_line_and_health(service):
    client, engine, _ = service
    status, body = client.call("/v1/health")
    assert status == 200
    assert body["bundle"]["bundle_hash"] == engine.bundle.hash and body["libraries"] == ["clips"]
    assert body["bundle"]["missing_stages"] == ["t2m", "m2t"]
    assert body["bundle"]["precision"] == "fp32"


def test_health_serves_the_request_limits_from_where_they_are_defined(service):
    from backend import sequence
    from backend.service import limits, paths, sequences
    from backend.service.routes.health import served_limits

    client, _, _ = service
    _, body = client.call("/v1/health")
    served = body["limits"]
    assert served == served_limits()
    assert (served["max_text_chars"], served["max_frames"], served["max_seconds"]) == (300, 196, 9.8)
    assert (served["max_samples"], served["max_iterations"], served["max_guidance"], served["max_k"]) == (
        16,
        100,
        50,
        100,
    )
    assert (served["max_caption_motions"], served["max_beams"], served["max_caption_tokens"]) == (16, 8, 64)
    assert (served["max_added_motions"], served["max_stored_text_chars"]) == (16, 1000)
    assert (served["max_segments"], served["min_segment_seconds"], served["max_sequence_seconds"]) == (64, 0.4, 300)
    assert (served["max_path_points"], served["max_path_metres"]) == (4096, 1000)
    # each read from the module that enforces it, not a copy
    assert served["max_samples"] == limits.MAX_SAMPLES and served["max_seed"] == limits.MAX_SEED
    assert (
        served["max_segments"] == sequence.MAX_SEGMENTS and served["max_sequence_seconds"] == sequence.MAX_TOTAL_SECONDS
    )
    assert served["min_segment_seconds"] == sequences.MIN_SEGMENT_SECONDS
    assert served["max_path_points"] == paths.MAX_PATH_POINTS and served["max_path_metres"] == paths.MAX_PATH_METRES
    assert all(name.startswith(("max_", "min_")) and isinstance(v, (int, float)) for name, v in served.items())


def test_the_service_decodes_in_the_precision_it_was_given(tmp_path):
    from backend.service.process import serve
    from backend.service.state import ServiceState

    state = ServiceState(str(make_tiny_bundle(tmp_path)), None, precision="bf16")
    state.load()
    assert state.status == "ready" and state.engine.precision == "bf16"
    with pytest.raises(ValueError, match="--precision must be one of"):
        serve(precision="fp16")


def test_openapi_document_lists_the_endpoints_and_422(service):
    client, _, _ = service
    status, document = client.call("/v1/openapi.json")
    assert status == 200
    assert {"/v1/health", "/v1/search", "/v1/embed", "/v1/libraries"} <= set(document["paths"])
    assert "422" in document["paths"]["/v1/search"]["post"]["responses"]


def test_search_by_text_matches_the_library(service):
    client, engine, data = service
    from backend.library import Library

    status, body = client.call("/v1/search", {"text": "a person walks", "library": "clips", "k": 3})
    assert status == 200 and len(body["hits"]) == 3
    library = Library.open(Path(data).parent / "libraries" / "clips")
    expected = library.search_text(engine, "a person walks", k=3)
    assert [h["id"] for h in body["hits"]] == [h.id for h in expected]
    np.testing.assert_allclose([h["score"] for h in body["hits"]], [h.score for h in expected], atol=1e-6)
    assert body["hits"][0]["caption"] == expected[0].caption


def test_search_by_joints(service):
    client, engine, _ = service
    status, body = client.call("/v1/search", {"joints": _joints(), "library": "clips", "k": 2})
    assert status == 200 and len(body["hits"]) == 2


def test_embed(service):
    client, engine, _ = service
    status, body = client.call("/v1/embed", {"text": "a person walks"})
    assert status == 200 and body["kind"] == "text"
    np.testing.assert_allclose(body["embedding"], engine.embed_text(["a person walks"])[0], atol=1e-6)
    status, body = client.call("/v1/embed", {"joints": _joints()})
    assert status == 200 and np.asarray(body["embedding"]).shape == (4, 16)


BAD_REQUESTS = [
    ({"library": "clips"}, "body", "exactly one of"),
    ({"text": "a", "joints": _joints(), "library": "clips"}, "body", "exactly one of"),
    ({"text": ""}, "text", "empty"),
    ({"text": "   ", "library": "clips"}, "text", "empty"),
    ({"text": "x" * 301, "library": "clips"}, "text", "300"),
    ({"text": 5, "library": "clips"}, "text", "string"),
    ({"text": "a"}, "library", "required"),
    ({"text": "a", "library": "clips", "k": 0}, "k", "greater"),
    ({"text": "a", "library": "clips", "k": "many"}, "k", "integer"),
    ({"text": "a", "library": "../etc"}, "library", "pattern"),
    ({"joints": _joints(197), "library": "clips"}, "joints", "196"),
    ({"joints": [[[0, 0, 0]] * 21] * 30, "library": "clips"}, "joints", "22"),
    ({"joints": [[[0, 0]] * 22] * 30, "library": "clips"}, "joints", "22 x 3"),
    ({"joints": "nope", "library": "clips"}, "joints", "list"),
    ({"joints": _joints(3), "library": "clips"}, "joints", "at least"),  # too short for the VQ encoder
]


@pytest.mark.parametrize("body,field,words", BAD_REQUESTS)
def test_bad_input_is_422_naming_the_field(service, body, field, words):
    client, _, _ = service
    status, answer = client.call("/v1/search", body)
    assert status == 422, answer
    assert answer["error"].startswith(f"{field}:") or f"; {field}:" in answer["error"], answer
    assert words.lower() in answer["error"].lower(), answer


def test_nan_joints_and_non_json(service):
    client, _, _ = service
    joints = _joints()
    joints[3][5][1] = math.nan
    status, answer = client.call("/v1/search", raw=json.dumps({"joints": joints, "library": "clips"}).encode())
    assert status == 422 and answer["error"].startswith("joints:") and "finite" in answer["error"]
    status, answer = client.call("/v1/search", raw=b"{not json")
    assert status == 422 and answer["error"].startswith("body:")


def test_unknown_library_is_404(service):
    client, _, _ = service
    status, answer = client.call("/v1/search", {"text": "a", "library": "missing"})
    assert status == 404 and "library" in answer["detail"]


def test_oversize_body_is_413(service):
    client, _, _ = service
    status, answer = client.call("/v1/search", raw=b" " * (32 * 1024 * 1024 + 1))
    assert status == 413 and "32 MB" in answer["detail"]


def _raw_call(port: int, method: str, path: str, headers: dict, body=None, chunks=None) -> tuple[int, dict]:
    import http.client

    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    try:
        if chunks is not None:
            connection.request(
                method,
                path,
                body=iter(chunks),
                headers={**headers, "Transfer-Encoding": "chunked"},
                encode_chunked=True,
            )
        else:
            connection.request(method, path, body=body, headers=headers)
        response = connection.getresponse()
        return response.status, json.loads(response.read() or b"null")
    finally:
        connection.close()


def test_the_token_comes_before_everything_else(service):
    """Without the token: 401 for the schema and docs pages, for bodies that are not JSON and for
    bodies over the limit, before any of them is looked at."""
    client, _, _ = service
    port = int(client.base.rsplit(":", 1)[1])
    for path in ("/openapi.json", "/docs", "/redoc", "/v1/openapi.json", "/v1/nowhere"):
        status, answer = client.call(path, token=None)
        assert status == 401 and "token" in answer["detail"], path
    assert client.call("/docs")[0] == 404 and client.call("/openapi.json")[0] == 404  # FastAPI's pages are off
    status, answer = client.call("/v1/search", raw=b"{not json", token=None)
    assert status == 401, answer
    status, _ = _raw_call(
        port, "POST", "/v1/search", {"Content-Type": "application/json"}, body=b" " * (32 * 1024 * 1024 + 1)
    )
    assert status == 401


def test_a_streamed_body_over_the_limit_is_413(service):
    client, _, _ = service
    port = int(client.base.rsplit(":", 1)[1])
    headers = {"Content-Type": "application/json", "Authorization": f"Bearer {client.token}"}
    status, answer = _raw_call(port, "POST", "/v1/search", headers, chunks=[b" " * (1024 * 1024)] * 33)
    assert status == 413 and "32 MB" in answer["detail"], answer
    body = json.dumps({"text": "a person walks", "library": "clips", "k": 2}).encode()
    status, answer = _raw_call(port, "POST", "/v1/search", headers, chunks=[body[:10], body[10:]])
    assert status == 200 and len(answer["hits"]) == 2, answer  # a small streamed body is read whole


@pytest.mark.parametrize(
    "text,words",
    [("walk \ud800", "surrogate"), ("walk\u0000", "control character"), ("walk\u001b[2J", "control character")],
)
def test_texts_no_encoder_can_take_are_422(service, text, words):
    client, _, _ = service
    for path, extra in (("/v1/search", {"library": "clips"}), ("/v1/embed", {})):
        status, answer = client.call(path, {"text": text, **extra})  # json.dumps writes \ud800 as an escape
        assert status == 422 and answer["error"].startswith("text:") and words in answer["error"], (path, answer)
    status, answer = client.call("/v1/search", {"text": "walk\tslowly\n", "library": "clips"})
    assert status == 200  # tabs and line breaks are text


def test_coordinates_past_any_motion_are_422(service):
    client, _, _ = service
    joints = (np.asarray(_joints()) * 1e20).tolist()
    status, answer = client.call("/v1/search", {"joints": joints, "library": "clips"})
    assert status == 422 and answer["error"].startswith("joints:") and "within" in answer["error"], answer


def test_a_body_of_many_wrong_values_gets_a_short_answer(service):
    """A field's check stops at its first bad value: one problem per field, however many there are."""
    client, _, _ = service
    joints = [[[None, True, False]] * 22] * 150  # 9,900 wrong numbers
    raw = json.dumps({"joints": joints, "library": "clips", "k": "many", "extra": 1}).encode()
    request = urllib.request.Request(
        client.base + "/v1/search",
        data=raw,
        headers={"Content-Type": "application/json", "Authorization": f"Bearer {client.token}"},
    )
    with pytest.raises(urllib.error.HTTPError) as caught:
        urllib.request.urlopen(request, timeout=60)
    text = caught.value.read()
    assert caught.value.code == 422 and len(text) < 2_000, len(text)
    answer = json.loads(text)
    assert answer["errors"] == 1 and [e["loc"] for e in answer["detail"]] == [["body", "extra"]], answer
    raw = json.dumps({"joints": joints, "library": "clips", "k": "many"}).encode()
    status, answer = client.call("/v1/search", raw=raw)
    assert status == 422 and answer["errors"] == 2 and len(answer["detail"]) == 2, answer
    assert "joints: must be numbers; frame 0 holds null" in answer["error"] and "k:" in answer["error"], answer


@pytest.mark.parametrize(
    "path,body",
    [
        ("/v1/search", {"text": "a", "library": "clips", "kk": 5}),
        ("/v1/embed", {"text": "a", "kk": 5}),
        ("/v1/search", {"text": "a", "library": "clips", "k": True}),
    ],
)
def test_unknown_fields_and_booleans_for_numbers_are_422(service, path, body):
    client, _, _ = service
    status, answer = client.call(path, body)
    assert status == 422, answer


def test_token_required(service):
    client, _, _ = service
    for token in (None, "wrong", client.token + "x"):
        for path, body in (("/v1/health", None), ("/v1/search", {"text": "a", "library": "clips"})):
            status, answer = client.call(path, body, token=token)
            assert status == 401, (path, token)
            assert "token" in answer["detail"]


def test_concurrent_clients(service):
    client, _, _ = service
    texts = ["a person walks", "someone jumps", "a man runs", "a woman waves"]
    single = {t: client.call("/v1/search", {"text": t, "library": "clips", "k": 3}) for t in texts}

    def one_client(index: int) -> list:
        return [
            client.call("/v1/search", {"text": texts[(index + i) % 4], "library": "clips", "k": 3}) for i in range(5)
        ]

    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(one_client, range(8)))
    for index, answers in enumerate(results):
        for i, answer in enumerate(answers):
            assert answer == single[texts[(index + i) % 4]]


def test_non_loopback_host_refused():
    result = subprocess.run(
        [sys.executable, "-m", "backend", "serve", "--host", "0.0.0.0"],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and "loopback" in result.stderr and result.stdout == ""


def test_sigterm_and_orphan_exit(tmp_path):
    process, ready = _launch(["--bundle", str(tmp_path / "no-bundle")])  # serves health even without models
    client = Client(ready["port"], ready["token"])
    status, body = client.call("/v1/health")
    assert status == 200 and body["status"] in ("loading", "error")
    assert client.call("/v1/search", {"text": "a", "library": "x"})[0] == 503
    process.send_signal(signal.SIGTERM)
    assert process.wait(30) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after shutting down
    # A service whose parent dies exits by itself: launch it from a shell that is then killed.
    launcher = subprocess.Popen(
        ["sh", "-c", f'"{sys.executable}" -m backend serve --bundle "{tmp_path}/none" & echo $!; wait'],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        text=True,
    )
    child = int(launcher.stdout.readline())
    json.loads(launcher.stdout.readline())  # ready
    launcher.kill()
    launcher.wait(10)
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the orphaned service did not exit")


def _delete(client: Client, path: str, token: str | None = "default"):
    request = urllib.request.Request(
        client.base + path,
        method="DELETE",
        headers={"Authorization": f"Bearer {client.token if token == 'default' else token}"},
    )
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


def test_library_management(service):
    client, _, _ = service
    assert client.call("/v1/libraries", {"name": "posted"})[0] == 201
    assert client.call("/v1/libraries", {"name": "posted"})[0] == 409
    assert client.call("/v1/libraries", {"name": "../x"})[0] == 422
    status, body = client.call(
        "/v1/libraries/posted/motions",
        {
            "motions": [
                {"id": "take1", "joints": _joints(40, seed=1), "captions": ["a posted take"], "tags": ["blender"]},
                {"id": "take2", "joints": _joints(30, seed=2), "captions": ["another take"]},
            ]
        },
    )
    assert status == 200 and body["count"] == 2, body
    assert client.call("/v1/libraries/posted/motions", {"motions": [{"id": "take1", "joints": _joints()}]})[0] == 409
    status, body = client.call("/v1/search", {"joints": _joints(40, seed=1), "library": "posted", "k": 1})
    assert status == 200 and body["hits"][0]["id"] == "take1" and body["hits"][0]["caption"] == "a posted take"
    assert client.call("/v1/libraries", None)[1]["libraries"] == ["clips", "posted"]
    status, motion = client.call("/v1/libraries/posted/motions/take2")
    assert status == 200 and motion["id"] == "take2" and motion["captions"] == ["another take"]
    np.testing.assert_allclose(motion["joints"], _joints(30, seed=2), atol=1e-5)
    assert client.call("/v1/libraries/posted/motions/nope")[0] == 404
    status, clip = client.call("/v1/libraries/clips/motions/000000")  # a features file: recovered to joints
    assert status == 200 and np.asarray(clip["joints"]).shape == (clip["frames"], 22, 3) and clip["captions"]
    assert _delete(client, "/v1/libraries/posted/motions/take1") == (200, {"name": "posted", "count": 1})
    assert _delete(client, "/v1/libraries/posted/motions/take1")[0] == 404
    assert _delete(client, "/v1/libraries/nowhere/motions/take1")[0] == 404
    assert _delete(client, "/v1/libraries/posted/motions/take2", token="wrong")[0] == 401
    status, body = client.call("/v1/search", {"text": "a take", "library": "posted", "k": 5})
    assert status == 200 and [h["id"] for h in body["hits"]] == ["take2"]


def test_library_texts_that_could_not_be_written_back_are_422(service):
    client, _, _ = service
    assert client.call("/v1/libraries", {"name": "texts"})[0] == 201
    for field in ("captions", "tags"):
        status, answer = client.call(
            "/v1/libraries/texts/motions",
            {"motions": [{"id": "bad", "joints": _joints(), field: ["fine", "walk \ud800"]}]},
        )
        assert status == 422 and f"motions.{field}:" in answer["error"] and "item 1" in answer["error"], answer
    status, answer = client.call(
        "/v1/libraries/texts/motions", {"motions": [{"id": "blank", "joints": _joints(), "captions": [""]}]}
    )  # what a captioner may leave: stored as is
    assert status == 200, answer
    joints = _joints()
    joints[0][0][0] = True
    status, answer = client.call("/v1/libraries/texts/motions", {"motions": [{"id": "b", "joints": joints}]})
    assert status == 422 and "joints" in answer["error"], answer
    status, answer = client.call(
        "/v1/libraries/texts/motions", {"motions": [{"id": "ok", "joints": _joints(), "extra": 1}]}
    )
    assert status == 422 and "extra" in answer["error"], answer
    assert [h["id"] for h in client.call("/v1/search", {"text": "a take", "library": "texts"})[1]["hits"]] == ["blank"]


def test_concurrent_creates_of_one_library_make_it_once(service):
    client, _, _ = service
    with ThreadPoolExecutor(6) as pool:
        statuses = sorted(pool.map(lambda _: client.call("/v1/libraries", {"name": "raced"})[0], range(6)))
    assert statuses == [201] + [409] * 5, statuses


# -- generation --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def generation_service(tmp_path_factory):
    from tests.backend.bundle_helpers import make_tiny_full_bundle

    bundle = make_tiny_full_bundle(tmp_path_factory.mktemp("gen-srv"), with_m2t=True)
    process, ready = _launch(["--bundle", str(bundle)])
    client = Client(ready["port"], ready["token"])
    for _ in range(300):
        status, body = client.call("/v1/health")
        if body.get("status") != "loading":
            break
        time.sleep(0.1)
    assert body["status"] == "ready", body
    yield client, Engine(bundle, device="cpu", batching=False)
    process.terminate()
    process.wait(30)


def test_generate_happy_path_matches_the_engine(generation_service):
    client, engine = generation_service
    status, health = client.call("/v1/health")
    assert "t2m" in health["bundle"]["stages"] and health["bundle"]["generation"]["guidance"] == 4.0
    status, body = client.call("/v1/generate", {"text": "a person walks", "seconds": 2.0, "seed": 5, "samples": 2})
    assert status == 200, body
    assert body["fps"] == 20.0 and body["frames"] == 40 and body["text"] == "a person walks"
    assert body["guidance"] == 4.0 and body["iterations"] == 4
    assert [s["seed"] for s in body["samples"]] == [5, 6]
    joints = np.asarray([s["joints"] for s in body["samples"]])
    assert joints.shape == (2, 40, 22, 3)
    expected = engine.generate("a person walks", seconds=2.0, seed=5, samples=2)[0].joints()
    np.testing.assert_allclose(joints, expected, atol=1e-4)
    status, body = client.call("/v1/generate", {"text": "a man jumps", "frames": 24, "guidance": 0, "iterations": 2})
    assert status == 200 and body["frames"] == 24 and body["guidance"] == 0 and body["iterations"] == 2
    status, body = client.call("/v1/generate", {"text": "a man jumps"})  # the length estimator decides
    assert status == 200 and body["frames"] % 4 == 0 and len(body["samples"][0]["joints"]) == body["frames"]


def test_ranked_generation_returns_the_matches_best_first(generation_service):
    client, engine = generation_service
    status, body = client.call(
        "/v1/generate", {"text": "a person walks", "frames": 40, "seed": 5, "samples": 3, "rank": True}
    )
    assert status == 200, body
    expected = engine.generate("a person walks", frames=40, seed=5, samples=3, rank=True)[0]
    assert [s["seed"] for s in body["samples"]] == [s.seed for s in expected.samples]
    assert [s["match"] for s in body["samples"]] == pytest.approx([s.match for s in expected.samples], abs=1e-5)
    assert sorted(s["seed"] for s in body["samples"]) == [5, 6, 7]
    status, body = client.call("/v1/generate", {"text": "a person walks", "frames": 40, "samples": 2})
    # unranked: seed order, each sample still with its match; an uncalibrated bundle has no threshold
    assert status == 200 and [s["seed"] for s in body["samples"]] == [0, 1]
    assert all(isinstance(s["match"], float) for s in body["samples"]) and body["match_threshold"] is None
    status, body = client.call("/v1/generate", {"text": "a person walks", "rank": "maybe"})
    assert status == 422 and "rank" in body["error"]
    for field, value in (
        ("samples", True),
        ("seconds", True),
        ("guidance", True),
        ("frames", 40.5),
        ("frames", "40"),
        ("seed", False),
    ):
        status, body = client.call("/v1/generate", {"text": "a person walks", field: value})
        assert status == 422 and field in body["error"], (field, body)
    # an integer written 40.0 is an integer, as JSON Schema (and so the OpenAPI document) has it
    status, body = client.call("/v1/generate", {"text": "a person walks", "frames": 40.0, "samples": 1.0})
    assert status == 200 and body["frames"] == 40 and len(body["samples"]) == 1, body


def _decoded(sample: dict) -> np.ndarray:
    import base64

    assert isinstance(sample["joints"], str) and len(sample["shape"]) == 3
    return np.frombuffer(base64.b64decode(sample["joints"]), dtype="<f4").reshape(sample["shape"])


def test_base64_joints_are_the_engines_float32_bytes(generation_service):
    client, engine = generation_service
    request = {"text": "a person walks", "frames": 40, "seed": 3, "samples": 2}
    status, listed = client.call("/v1/generate", request)
    status, packed = client.call("/v1/generate", {**request, "joints_format": "base64"})
    assert status == 200, packed
    assert listed["joints_format"] == "list" and packed["joints_format"] == "base64"
    assert [s["seed"] for s in packed["samples"]] == [3, 4] and packed["frames"] == 40
    decoded = np.stack([_decoded(s) for s in packed["samples"]])
    assert decoded.shape == (2, 40, 22, 3) and all(s["shape"] == [40, 22, 3] for s in packed["samples"])
    expected = engine.generate("a person walks", frames=40, seed=3, samples=2)[0].joints()
    np.testing.assert_allclose(decoded, expected.astype(np.float32), atol=1e-6)  # unrounded
    np.testing.assert_allclose(decoded, np.asarray([s["joints"] for s in listed["samples"]]), atol=0.6e-5)
    status, body = client.call(
        "/v1/inpaint",
        {
            "text": "a person sits",
            "joints": decoded[0].tolist(),
            "keep": [[0, 20]],
            "frames": 60,
            "joints_format": "base64",
        },
    )
    assert status == 200, body
    inpainted = _decoded(body["samples"][0])
    assert inpainted.shape == (60, 22, 3) and body["joints_format"] == "base64" and np.isfinite(inpainted).all()


def test_inpaint_continue_and_in_between(generation_service):
    client, _ = generation_service
    status, body = client.call("/v1/generate", {"text": "a person walks", "frames": 48})
    source = body["samples"][0]["joints"]
    status, body = client.call(
        "/v1/inpaint", {"text": "a person sits", "joints": source, "keep": [[0, 40]], "frames": 96, "samples": 2}
    )
    assert status == 200, body
    assert body["frames"] == 96 and np.asarray([s["joints"] for s in body["samples"]]).shape == (2, 96, 22, 3)
    status, body = client.call("/v1/inpaint", {"text": "a person turns", "joints": source, "keep": [[0, 16], [32, 44]]})
    assert status == 200 and body["frames"] == 44
    # the kept frames come back exactly as sent (float32), the lock on or off
    sent = np.asarray(source, dtype=np.float32)
    for foot_lock in (True, False):
        status, body = client.call(
            "/v1/inpaint",
            {
                "text": "a person turns",
                "joints": source,
                "keep": [[0, 16], [32, 44]],
                "foot_lock": foot_lock,
                "joints_format": "base64",
            },
        )
        assert status == 200 and body["foot_lock"] is foot_lock, body
        answer = _decoded(body["samples"][0])
        assert np.array_equal(answer[:16], sent[:16]) and np.array_equal(answer[32:44], sent[32:44])


def test_generated_motion_is_fitted_and_locked_unless_asked_not_to(generation_service):
    from backend.motion.features import bone_lengths
    from backend.motion.skeleton import T2M

    client, engine = generation_service
    request = {"text": "a person walks", "frames": 40, "seed": 4, "samples": 2, "joints_format": "base64"}
    for foot_lock in (True, False, None):
        status, body = client.call(
            "/v1/generate", request if foot_lock is None else {**request, "foot_lock": foot_lock}
        )
        assert status == 200, body
        assert body["foot_lock"] is (foot_lock is not False)  # on unless asked not to
        expected = engine.generate("a person walks", frames=40, seed=4, samples=2, foot_lock=foot_lock is not False)[0]
        for sample, mine in zip(body["samples"], expected.samples):
            joints = _decoded(sample)
            np.testing.assert_allclose(joints, mine.joints, atol=1e-6)
            error = np.abs(bone_lengths(joints.astype(np.float64))[:, 1:] - np.asarray(T2M.bone_lengths)[1:]).max()
            assert error < 1e-3  # rigid bones, the skeleton's, within 1 mm
            assert set(sample["fit"]) == {"hand_median", "hand_p95", "foot_median", "foot_p95", "unreachable_fraction"}
            assert sample["fit"] == pytest.approx(mine.fit, abs=1e-6)
    for value in (1, 0, "true", "false", None, [True]):  # a boolean, nothing else
        status, answer = client.call("/v1/generate", {"text": "a person walks", "foot_lock": value})
        assert status == 422 and answer["error"].startswith("foot_lock:") and "boolean" in answer["error"], (
            value,
            answer,
        )
        status, answer = client.call(
            "/v1/inpaint", {"text": "a", "joints": _joints(), "keep": [[0, 8]], "foot_lock": value}
        )
        assert status == 422 and answer["error"].startswith("foot_lock:"), (value, answer)


GENERATE_BAD = [
    ({}, "text", "required"),
    ({"text": 5}, "text", "string"),
    ({"text": ""}, "text", "empty"),
    ({"text": "  "}, "text", "empty"),
    ({"text": "x" * 301}, "text", "300"),
    ({"text": "a", "frames": 200}, "frames", "196"),
    ({"text": "a", "frames": 62}, "frames", "multiple of 4"),
    ({"text": "a", "frames": "many"}, "frames", "integer"),
    ({"text": "a", "seconds": 10.0}, "seconds", "9.8"),
    ({"text": "a", "seconds": 0}, "seconds", "greater"),
    ({"text": "a", "seconds": 1.0, "frames": 20}, "body", "at most one"),
    ({"text": "a", "samples": 17}, "samples", "16"),
    ({"text": "a", "samples": 0}, "samples", "greater"),
    ({"text": "a", "seed": -1}, "seed", "greater"),
    ({"text": "a", "guidance": -1}, "guidance", "greater"),
    ({"text": "a", "iterations": 0}, "iterations", "greater"),
    ({"text": "a", "colour": "red"}, "colour", "extra"),
    ({"text": "a", "joints_format": "npy"}, "joints_format", "'list' or 'base64'"),
    ({"text": "a", "foot_lock": "yes"}, "foot_lock", "boolean"),
    ({"text": "a", "foot_lock": 1}, "foot_lock", "boolean"),
]


@pytest.mark.parametrize("body,field,words", GENERATE_BAD)
def test_generate_bad_input_is_422_naming_the_field(generation_service, body, field, words):
    client, _ = generation_service
    status, answer = client.call("/v1/generate", body)
    assert status == 422, answer
    assert answer["error"].startswith(f"{field}:") or f"; {field}:" in answer["error"], answer
    assert words.lower() in answer["error"].lower(), answer


INPAINT_BAD = [
    ({"keep": [[0, 8]]}, "joints", "required"),
    ({"joints": _joints(30)}, "keep", "required"),
    ({"joints": _joints(30), "keep": []}, "keep", "at least 1"),
    ({"joints": _joints(30), "keep": [[8, 4]]}, "keep", "start < end"),
    ({"joints": _joints(30), "keep": [[0, 28]], "frames": 16}, "keep", "past"),
    ({"joints": _joints(30), "keep": [[1, 3]]}, "keep", "no whole"),
    ({"joints": [[[0, 0, 0]] * 21] * 30, "keep": [[0, 8]]}, "joints", "22"),
    ({"joints": _joints(197), "keep": [[0, 8]]}, "joints", "196"),
]


@pytest.mark.parametrize("body,field,words", INPAINT_BAD)
def test_inpaint_bad_input_is_422_naming_the_field(generation_service, body, field, words):
    client, _ = generation_service
    status, answer = client.call("/v1/inpaint", {"text": "a person sits", **body})
    assert status == 422, answer
    assert answer["error"].startswith(f"{field}:") or f"; {field}:" in answer["error"], answer
    assert words.lower() in answer["error"].lower(), answer


def test_generate_nan_non_json_oversize_and_token(generation_service):
    client, _ = generation_service
    joints = _joints()
    joints[3][5][1] = math.nan
    status, answer = client.call(
        "/v1/inpaint", raw=json.dumps({"text": "a", "joints": joints, "keep": [[0, 8]]}).encode()
    )
    assert status == 422 and answer["error"].startswith("joints:") and "finite" in answer["error"]
    status, answer = client.call("/v1/generate", raw=json.dumps({"text": "a", "guidance": math.nan}).encode())
    assert status == 422 and answer["error"].startswith("guidance:")
    status, answer = client.call("/v1/generate", raw=b"{not json")
    assert status == 422 and answer["error"].startswith("body:")
    status, answer = client.call("/v1/generate", raw=b"\xb3\xb3")  # not even UTF-8: still a 422, not a 400
    assert status == 422 and answer["error"].startswith("body:")
    status, answer = client.call("/v1/inpaint", raw=b" " * (32 * 1024 * 1024 + 1))
    assert status == 413 and "32 MB" in answer["detail"]
    for token in (None, "wrong"):
        assert client.call("/v1/generate", {"text": "a", "frames": 8}, token=token)[0] == 401


def test_generate_without_t2m_stage_is_409(service):
    client, _, _ = service
    status, answer = client.call("/v1/generate", {"text": "a person walks", "frames": 40})
    assert status == 409 and answer["detail"].startswith("t2m:") and "no t2m stage" in answer["detail"]
    status, answer = client.call("/v1/inpaint", {"text": "a", "joints": _joints(), "keep": [[0, 8]]})
    assert status == 409


def test_openapi_documents_generation(generation_service):
    client, _ = generation_service
    status, document = client.call("/v1/openapi.json")
    for path in ("/v1/generate", "/v1/inpaint"):
        responses = document["paths"][path]["post"]["responses"]
        assert {"200", "401", "409", "413", "422", "503"} <= set(responses), responses
    properties = document["components"]["schemas"]["GenerateRequest"]["properties"]

    def maximum(field: str):  # optional fields are anyOf [the number, null]
        schema = properties[field]
        return schema.get("maximum", next((s.get("maximum") for s in schema.get("anyOf", []) if "maximum" in s), None))

    assert (maximum("samples"), maximum("frames"), maximum("seconds")) == (16, 196, 9.8)
    assert (
        properties["joints_format"]["enum"] == ["list", "base64"] and properties["joints_format"]["default"] == "list"
    )
    assert "float32" in properties["joints_format"]["description"]
    inpaint = document["components"]["schemas"]["InpaintRequest"]["properties"]
    assert inpaint["joints_format"]["enum"] == ["list", "base64"]
    for schema in (properties, inpaint):
        assert schema["foot_lock"]["type"] == "boolean" and schema["foot_lock"]["default"] is True
        assert "planted feet" in schema["foot_lock"]["description"]
    response = document["components"]["schemas"]["GenerateResponse"]["properties"]
    assert response["foot_lock"]["type"] == "boolean"
    sample = document["components"]["schemas"]["GeneratedSample"]["properties"]
    assert {"type": "string"} in sample["joints"]["anyOf"] and "shape" in sample
    assert "hand_median" in sample["fit"]["description"]


def test_eight_concurrent_generate_clients(generation_service):
    client, _ = generation_service

    def body(index: int, i: int) -> dict:
        return {
            "text": ["a person walks", "a man jumps", "someone waves"][(index + i) % 3],
            "frames": 16 + 8 * ((index + i) % 4),
            "seed": index * 10 + i,
            "iterations": 2,
        }

    def one_client(index: int) -> list:
        return [(body(index, i), client.call("/v1/generate", body(index, i))) for i in range(10)]

    with ThreadPoolExecutor(8) as pool:
        results = [r for part in pool.map(one_client, range(8)) for r in part]
    assert len(results) == 80
    for request, (status, answer) in results:
        assert status == 200, answer
        assert answer["samples"][0]["seed"] == request["seed"]
        assert np.asarray(answer["samples"][0]["joints"]).shape == (request["frames"], 22, 3)


# -- captions ----------------------------------------------------------------------------------------
def test_caption_one_motion_or_a_list_matches_the_engine(generation_service):
    client, engine = generation_service
    status, health = client.call("/v1/health")
    assert "m2t" in health["bundle"]["stages"] and health["bundle"]["captioning"] == {"beams": 2, "max_new_tokens": 6}
    joints = _joints(30, seed=3)
    status, body = client.call("/v1/caption", {"joints": joints})
    assert status == 200, body
    assert body == {"captions": engine.caption([np.asarray(joints)]), "beams": 2, "max_new_tokens": 6}
    motions = [_joints(30, seed=4), _joints(60, seed=5), _joints(12, seed=6)]
    status, body = client.call("/v1/caption", {"joints": motions, "beams": 1, "max_new_tokens": 4})
    assert status == 200, body
    assert body["captions"] == engine.caption([np.asarray(m) for m in motions], beams=1, max_new_tokens=4)
    features = np.random.default_rng(7).normal(size=(40, 263))
    status, body = client.call("/v1/caption", {"features": [features.tolist(), features[:20].tolist()], "beams": 1})
    assert status == 200, body
    assert body["captions"] == engine.caption([features, features[:20]], beams=1)
    assert all(isinstance(c, str) and c for c in body["captions"])


CAPTION_BAD = [
    ({}, "body", "exactly one of 'joints' or 'features'"),
    ({"joints": _joints(30), "features": [[0.0] * 263] * 8}, "body", "exactly one"),
    ({"joints": [[[0, 0, 0]] * 21] * 30}, "joints", "22"),
    ({"joints": _joints(197)}, "joints", "196"),
    ({"joints": _joints(3)}, "joints", "at least 5 frames (4 motion frames"),
    ({"joints": [_joints(30)] * 17}, "joints", "1 to 16 motions"),
    ({"joints": [_joints(30), [[[0, 0, 0]] * 22]]}, "joints", "motion 1: needs at least 5 frames"),
    ({"features": [[0.0] * 10] * 20}, "features", "(T, 263)"),
    ({"features": [[0.0] * 263, [0.0] * 262]}, "features", "frame 1 has 262"),
    ({"features": [[0.0] * 263] * 197}, "features", "196"),
    ({"features": [[[]]]}, "features", "must be numbers; frame 0 holds a list"),  # found by the fuzzer: a 500 once
    ({"joints": [[[[]]]]}, "joints", "frame 0 is not 22 x 3"),
    ({"joints": [[[True, 0, 0]] * 22] * 30}, "joints", "frame 0 holds true"),
    ({"joints": "nope"}, "joints", "a motion (a list of frames) or a list of motions; got a string"),
    ({"joints": _joints(30), "beams": 0}, "beams", "greater"),
    ({"joints": _joints(30), "beams": 9}, "beams", "8"),
    ({"joints": _joints(30), "max_new_tokens": 65}, "max_new_tokens", "64"),
    ({"joints": _joints(30), "text": "a person"}, "text", "extra"),
]


@pytest.mark.parametrize("body,field,words", CAPTION_BAD)
def test_caption_bad_input_is_422_naming_the_field(generation_service, body, field, words):
    client, _ = generation_service
    status, answer = client.call("/v1/caption", body)
    assert status == 422, answer
    assert answer["error"].startswith(f"{field}:") or f"; {field}:" in answer["error"], answer
    assert words.lower() in answer["error"].lower(), answer


def test_caption_nan_oversize_and_token(generation_service):
    client, _ = generation_service
    features = [[0.0] * 263 for _ in range(20)]
    features[4][7] = math.nan
    status, answer = client.call("/v1/caption", raw=json.dumps({"features": features}).encode())
    assert status == 422 and answer["error"].startswith("features:") and "finite" in answer["error"]
    status, answer = client.call("/v1/caption", raw=b" " * (32 * 1024 * 1024 + 1))
    assert status == 413
    for token in (None, "wrong"):
        assert client.call("/v1/caption", {"joints": _joints(30)}, token=token)[0] == 401


def test_caption_without_m2t_stage_is_409(service):
    client, _, _ = service
    status, answer = client.call("/v1/caption", {"joints": _joints(30)})
    assert status == 409 and answer["detail"].startswith("m2t:") and "no m2t stage" in answer["detail"]
    status, answer = client.call("/v1/caption", {"joints": [[[0, 0, 0]] * 21] * 30})
    assert status == 422  # a bad body is still named first


def test_openapi_documents_caption(generation_service):
    client, _ = generation_service
    status, document = client.call("/v1/openapi.json")
    responses = document["paths"]["/v1/caption"]["post"]["responses"]
    assert {"200", "401", "409", "413", "422", "503"} <= set(responses), responses
    properties = document["components"]["schemas"]["CaptionRequest"]["properties"]
    assert {"joints", "features", "beams", "max_new_tokens"} <= set(properties)
    beams = next(s for s in properties["beams"]["anyOf"] if "maximum" in s)
    assert beams["maximum"] == 8 and beams["minimum"] == 1
    assert set(document["components"]["schemas"]["CaptionResponse"]["properties"]) >= {"captions"}


def test_concurrent_caption_clients(generation_service):
    client, engine = generation_service
    motions = [_joints(20 + 4 * i, seed=20 + i) for i in range(6)]
    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(lambda m: client.call("/v1/caption", {"joints": m, "beams": 1}), motions))
    assert all(status == 200 for status, _ in answers), answers
    assert [body["captions"][0] for _, body in answers] == engine.caption([np.asarray(m) for m in motions], beams=1)


def test_parent_pid_watch(tmp_path):
    """--parent-pid: the service also exits when that process ends; a pid that does not exist is refused."""
    watched = subprocess.Popen(["sleep", "60"])
    process, ready = _launch(["--bundle", str(tmp_path / "none"), "--parent-pid", str(watched.pid)])
    assert Client(ready["port"], ready["token"]).call("/v1/health")[0] == 200
    watched.kill()
    watched.wait(10)
    try:
        assert process.wait(30) in (0, -signal.SIGTERM)
    finally:
        if process.poll() is None:
            process.kill()
    refused = subprocess.run(
        [sys.executable, "-m", "backend", "serve", "--parent-pid", str(watched.pid)],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode == 2 and "no such process" in refused.stderr
