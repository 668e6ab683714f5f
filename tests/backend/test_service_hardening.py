"""The service under hostile input and faults (issue #37), against real `python -m backend serve`
subprocesses: large bad bodies refused fast while health answers, stalled connections and the
open-file limit, the library cache, damaged libraries, a killed parent, a damaged stage, the
contract (OpenAPI, strict booleans, keep, messages, Host), and indexing a folder of BVH files."""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.backend.bundle_helpers import make_tiny_bundle, make_tiny_full_bundle, write_tiny_humanml3d

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}


class Service:
    def __init__(self, args: list[str], files_limit: tuple[int, int] | None = None, launcher: list[str] | None = None):
        def limit():
            if files_limit is not None:
                resource.setrlimit(resource.RLIMIT_NOFILE, files_limit)

        command = launcher or [sys.executable, "-m", "backend", "serve", *args]
        self.process = subprocess.Popen(
            command, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=limit
        )
        line = self.process.stdout.readline()
        if not line:
            self.process.kill()
            raise AssertionError(f"no ready line; stderr: {self.process.stderr.read()}")
        ready = json.loads(line)
        self.port, self.token = ready["port"], ready["token"]
        self.base = f"http://127.0.0.1:{self.port}"

    def call(
        self,
        path: str,
        body=None,
        method: str | None = None,
        raw: bytes | None = None,
        timeout: float = 60,
        headers: dict | None = None,
    ):
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        request = urllib.request.Request(
            self.base + path,
            data=data,
            method=method,
            headers={"Content-Type": "application/json", "Authorization": f"Bearer {self.token}", **(headers or {})},
        )
        try:
            with urllib.request.urlopen(request, timeout=timeout) as response:
                return response.status, json.loads(response.read())
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read() or b"null")

    def wait_ready(self, expected: str = "ready") -> dict:
        for _ in range(600):
            status, body = self.call("/v1/health")
            if body.get("status") != "loading":
                break
            time.sleep(0.1)
        assert body["status"] == expected, body
        return body

    def stop(self) -> str:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(30)
        return self.process.stderr.read()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("hardening")
    full = make_tiny_full_bundle(root / "full", with_m2t=True)
    small = make_tiny_bundle(root / "small")
    return root, full, small


@pytest.fixture(scope="module")
def service(files):
    root, full, _ = files
    (root / "libraries").mkdir()
    service = Service(["--bundle", str(full), "--library-root", str(root / "libraries")])
    service.wait_ready()
    yield service
    service.stop()


def _joints(frames: int = 30, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    return (
        np.cumsum(rng.normal(0, 0.01, size=(frames, 22, 3)), axis=0) + np.linspace(0, 1.5, 22)[None, :, None]
    ).tolist()


def _slowest_health(service: Service, stop: threading.Event, out: list) -> None:
    while not stop.is_set():
        start = time.perf_counter()
        try:
            service.call("/v1/health", timeout=30)
            out.append(time.perf_counter() - start)
        except OSError:
            out.append(float("inf"))
        time.sleep(0.05)


# -- item 1: one body must not stall the server -----------------------------------------------------------
@pytest.mark.parametrize(
    "path,body",
    [
        ("/v1/caption", b'{"joints":[[[' + b",".join([b"true"] * 1_000_000) + b"]]]}"),  # the issue's body, 5 MB
        ("/v1/caption", b'{"joints":[' + b",".join([b"[[true,1,1]]"] * 25_000) + b"]}"),  # under every count cap
        ("/v1/search", b'{"library":"x","joints":[[' + b",".join([b"[0,0,0]"] * 1_000_000) + b"]]}"),  # 8 MB
    ],
)
def test_a_large_bad_body_is_refused_at_once_and_health_keeps_answering(service, path, body):
    times, stop = [], threading.Event()
    poller = threading.Thread(target=_slowest_health, args=(service, stop, times), daemon=True)
    poller.start()
    start = time.perf_counter()
    try:
        status, answer = service.call(path, raw=body, timeout=60)
    finally:
        elapsed = time.perf_counter() - start
        stop.set()
        poller.join(60)
    assert status == 422 and (answer["error"].startswith("joints:") or answer["error"].startswith("body:")), answer
    assert answer["errors"] == 1, answer  # a field reports its first bad value, not every one
    assert elapsed < 3.0, elapsed  # today's main: 15 s and more, its health answers stalled all that time
    assert times and max(times) < 1.0, times


def test_the_body_caps_refuse_a_body_before_it_is_parsed():
    from fastapi.exceptions import RequestValidationError

    from backend.service.bodies import parse_body
    from backend.service.schemas import MotionQuery

    for body, words in (
        (b"[" * 200_000, "lists and objects"),
        (b'{"text":"a","k":[' + b"1," * 400_000 + b"1]}", "values"),
        (b"{" + b",".join(b'"k%d":1' % i for i in range(6000)) + b"}", "strings"),
    ):
        start = time.perf_counter()
        with pytest.raises(RequestValidationError) as caught:
            parse_body(MotionQuery, body)
        assert time.perf_counter() - start < 0.5
        assert words in caught.value.errors()[0]["msg"] and caught.value.errors()[0]["loc"] == ("body",)
    with pytest.raises(RequestValidationError) as caught:  # many unknown fields: counted, 20 listed
        parse_body(MotionQuery, json.dumps({"text": "a", **{f"f{i}": 1 for i in range(3000)}}).encode())
    assert len(caught.value.errors()) == 3000 and caught.value.errors()[0]["loc"] == ("body", "f0")


# -- item 2: stalled connections must not make the service unreachable ------------------------------------
def _stalled_connections(port: int, count: int) -> list[socket.socket]:
    stalled = []
    for _ in range(count):
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        sock.sendall(b"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # the head never ends
        stalled.append(sock)
    return stalled


def _closed_by_the_server(sock: socket.socket) -> bool:
    """Whether the server closed the connection (or answered it "busy" and closed it)."""
    sock.settimeout(10)
    try:
        data = sock.recv(4096)
    except ConnectionResetError:
        return True
    except (TimeoutError, socket.timeout):
        return False
    return data == b"" or data.startswith(b"HTTP/1.1 503")


def test_stalled_connections_under_a_low_file_limit_leave_the_service_reachable(files):
    """300 connections that never finish their headers, under macOS's default soft limit of 256 open
    files: health still answers (the limit is raised to the hard one), the stalled ones are closed
    after the header timeout, and stderr stays quiet."""
    _, _, small = files
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 4096:
        pytest.skip(f"the hard open-file limit is {hard}")
    service = Service(["--bundle", str(small)], files_limit=(256, 4096))
    stalled = []
    try:
        service.wait_ready()
        stalled = _stalled_connections(service.port, 300)
        start = time.perf_counter()
        assert service.call("/v1/health", timeout=10)[0] == 200
        assert time.perf_counter() - start < 2.0
        time.sleep(6.5)  # past the 5 s header timeout
        assert all(_closed_by_the_server(sock) for sock in stalled[:20])
    finally:
        for sock in stalled:
            sock.close()
        stderr = service.stop()
    assert len(stderr) < 20_000 and "Too many open files" not in stderr, stderr[-2000:]


def test_connections_past_the_cap_are_refused_at_once_without_using_up_files(files):
    """Soft = hard limit 160: nothing to raise; past the cap (160 - 96 = 64) new connections get a 503
    and are closed at once, so no accept fails for lack of descriptors; once the stalled ones time
    out, requests are served again."""
    _, _, small = files
    service = Service(["--bundle", str(small)], files_limit=(160, 160))
    stalled = []
    try:
        service.wait_ready()
        stalled = _stalled_connections(service.port, 150)
        refused = stalled[-10:]
        assert all(_closed_by_the_server(sock) for sock in refused)  # answered "busy" at once
        time.sleep(6.5)
        assert service.call("/v1/health", timeout=10)[0] == 200
    finally:
        for sock in stalled:
            sock.close()
        stderr = service.stop()
    assert "Too many open files" not in stderr and stderr.count("too many open connections") <= 2, stderr[-2000:]


def test_a_repeated_log_line_is_written_once_with_its_count():
    import logging

    from backend.service.connections import RepeatCollapser

    now = [0.0]
    collapser = RepeatCollapser(window=60, clock=lambda: now[0], summarise=False)
    records = [
        logging.LogRecord(
            "asyncio",
            logging.ERROR,
            __file__,
            1,
            "socket.accept() out of system resource",
            None,
            (OSError, OSError(24, "Too many open files"), None),
        )
        for _ in range(1000)
    ]
    shown = [r for r in records if collapser.filter(r)]
    assert len(shown) == 1 and collapser.repeats() == 999
    now[0] = 61.0
    later = logging.LogRecord(
        "asyncio",
        logging.ERROR,
        __file__,
        1,
        "socket.accept() out of system resource",
        None,
        (OSError, OSError(24, "Too many open files"), None),
    )
    assert collapser.filter(later) and "(and 999 more like it in the last 60 s" in later.getMessage()
    other = logging.LogRecord("uvicorn.error", logging.WARNING, __file__, 1, "something else", None, None)
    assert collapser.filter(other)
    # with a real clock: once the window closes, one line says how many were dropped
    logger, lines = logging.getLogger("lamp.test.repeats"), []

    class Keep(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())

    handler, timed = Keep(), RepeatCollapser(window=0.3)
    logger.addHandler(handler)
    logger.addFilter(timed)
    logger.propagate = False
    try:
        for _ in range(500):
            logger.error("socket.accept() out of system resource", exc_info=(OSError, OSError(24, "Too many"), None))
        time.sleep(0.6)
    finally:
        logger.removeHandler(handler)
        logger.removeFilter(timed)
    assert len(lines) == 2 and lines[1] == (
        "socket.accept() out of system resource: repeated 499 more times in 0.3 s (not shown)"
    ), lines


# -- item 3: the library cache evicts; libraries can be deleted ------------------------------------------
def test_many_libraries_under_a_low_file_limit_all_answer(files, tmp_path):
    _, _, small = files
    service = Service(["--bundle", str(small), "--library-root", str(tmp_path)], files_limit=(128, 128))
    try:
        service.wait_ready()
        for index in range(130):
            assert service.call("/v1/libraries", {"name": f"lib{index}"})[0] == 201
            status, answer = service.call("/v1/search", {"text": "a person walks", "library": f"lib{index}"})
            assert status == 200, (index, answer)  # today's main: 500 from about the 118th
        open_files = len(os.listdir(f"/proc/{service.process.pid}/fd"))
        assert open_files < 110, open_files
        assert service.call("/v1/libraries/lib3", method="DELETE") == (200, {"name": "lib3", "deleted": True})
        assert service.call("/v1/search", {"text": "a", "library": "lib3"})[0] == 404
        assert service.call("/v1/libraries/lib3", method="DELETE")[0] == 404
        assert "lib3" not in service.call("/v1/libraries")[1]["libraries"] and not (tmp_path / "lib3").exists()
    finally:
        service.stop()


# -- item 4: a damaged library answers 409 naming the file -----------------------------------------------
@pytest.mark.parametrize("file", ["embeddings.npy", "items.jsonl"])
def test_a_damaged_library_is_409_naming_the_file(service, files, file):
    root, full, _ = files
    from backend.library import build_from_humanml3d
    from backend.service.engine import Engine

    name = f"damaged-{file.split('.')[0]}"
    data = write_tiny_humanml3d(root / f"data-{name}", count=3)
    library = build_from_humanml3d(data, root / "libraries" / name, Engine(full))
    target = root / "libraries" / name / library.manifest["generation"] / file
    target.unlink()
    target.mkdir()
    for path, body in (
        ("/v1/search", {"text": "a person walks", "library": name}),
        ("/v1/libraries/" + name + "/motions", {"motions": [{"id": "x", "joints": _joints()}]}),
    ):
        status, answer = service.call(path, body)
        assert status == 409 and file in answer["detail"] and "cannot be read" in answer["detail"], answer


def test_a_motion_whose_source_left_the_root_is_409_and_not_served(service, files):
    root, full, _ = files
    from backend.library import build_from_humanml3d
    from backend.service.engine import Engine

    data = write_tiny_humanml3d(root / "data-linked", count=3)
    build_from_humanml3d(data, root / "libraries" / "linked", Engine(full))
    secret = root / "secret.npy"
    np.save(secret, np.zeros((10, 263), dtype=np.float32))
    (data / "new_joint_vecs" / "000000.npy").unlink()
    os.symlink(secret, data / "new_joint_vecs" / "000000.npy")
    status, answer = service.call("/v1/libraries/linked/motions/000000")
    assert status == 409 and "outside the library's root" in answer["detail"], answer
    assert service.call("/v1/libraries/linked/motions/000001")[0] == 200
    shutil.rmtree(data)
    status, answer = service.call("/v1/libraries/linked/motions/000001")
    assert status == 409 and f"indexed root {data.resolve()} is missing" in answer["detail"], answer


# -- item 6: the backend does not outlive a killed parent -------------------------------------------------
SLOW_SERVER = """
import sys, time
import backend.service.app as service_app
from backend.service.process import serve
made = service_app.create_app
def with_a_slow_route(state, token):
    app = made(state, token)
    @app.get("/v1/slow")
    def slow():
        time.sleep(60)   # a forward pass that cannot be interrupted
        return {}
    return app
service_app.create_app = with_a_slow_route
serve(bundle=sys.argv[1])
"""


def test_the_service_exits_within_3_s_of_its_parents_death_with_a_request_in_flight(files, tmp_path):
    _, _, small = files
    script = tmp_path / "slow_server.py"
    script.write_text(SLOW_SERVER)
    launcher = subprocess.Popen(
        ["sh", "-c", f'"{sys.executable}" "{script}" "{small}" & echo $!; wait'],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        text=True,
    )
    child = int(launcher.stdout.readline())
    ready = json.loads(launcher.stdout.readline())
    request = urllib.request.Request(
        f"http://127.0.0.1:{ready['port']}/v1/slow", headers={"Authorization": f"Bearer {ready['token']}"}
    )
    threading.Thread(target=lambda: _ignore(lambda: urllib.request.urlopen(request, timeout=90)), daemon=True).start()
    time.sleep(1.0)  # the request is in flight
    launcher.kill()
    launcher.wait(10)
    killed = time.monotonic()
    while time.monotonic() - killed < 30 and _running(child):
        time.sleep(0.05)
    took = time.monotonic() - killed
    if _running(child):
        os.kill(child, signal.SIGKILL)
    print(f"exited {took:.2f} s after its parent was killed")
    assert took < 3.0, took


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's exit is reaped whenever its new parent gets to it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _ignore(call):
    try:
        call()
    except OSError:
        pass


# -- item 8: a damaged stage disables only what needs it -------------------------------------------------
def test_a_damaged_captioning_stage_leaves_generation_serving(files, tmp_path):
    _, full, _ = files
    bundle = shutil.copytree(full, tmp_path / "bundle")
    (bundle / "m2t" / "model.safetensors").write_bytes(b"damaged")
    service = Service(["--bundle", str(bundle)])
    try:
        health = service.wait_ready()  # today's main: "error", and every endpoint 503
        assert (
            "m2t" in health["bundle"]["broken_stages"] and "hash mismatch" in health["bundle"]["broken_stages"]["m2t"]
        )
        assert "m2t" not in health["bundle"]["stages"] and "captioning" not in health["bundle"]
        status, body = service.call("/v1/generate", {"text": "a person walks", "frames": 16})
        assert status == 200 and len(body["samples"]) == 1
        status, answer = service.call("/v1/caption", {"joints": _joints()})
        assert status == 409 and answer["detail"].startswith("m2t:") and "cannot be used" in answer["detail"], answer
        assert "model.safetensors" in answer["detail"]
    finally:
        service.stop()


# -- item 7: the contract says what the validators do ------------------------------------------------------
def test_the_document_lists_401_on_every_operation_and_the_limits(service):
    status, document = service.call("/v1/openapi.json")
    assert status == 200
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            assert {"401", "403"} <= set(operation["responses"]), (method, path)
    schemas = document["components"]["schemas"]
    generate = schemas["GenerateRequest"]["properties"]
    frames = next(s for s in generate["frames"]["anyOf"] if s.get("type") == "integer")
    assert frames["multipleOf"] == 4 and frames["maximum"] == 196
    assert (generate["text"]["minLength"], generate["text"]["maxLength"]) == (1, 300)
    assert generate["rank"]["type"] == "boolean"
    query = schemas["MotionQuery"]
    assert query["oneOf"] == [{"required": ["text"]}, {"required": ["joints"]}]
    joints = query["properties"]["joints"]
    assert (joints["minItems"], joints["maxItems"]) == (5, 196)
    assert joints["items"]["minItems"] == joints["items"]["maxItems"] == 22
    assert joints["items"]["items"]["minItems"] == joints["items"]["items"]["maxItems"] == 3
    assert schemas["CaptionRequest"]["oneOf"] == [{"required": ["joints"]}, {"required": ["features"]}]
    keep = schemas["InpaintRequest"]["properties"]["keep"]
    assert "T - 1" in keep["description"] and "[[0, T - 1]] continues" in keep["description"]
    assert keep["items"]["items"]["maximum"] == 195
    assert document["paths"]["/v1/caption"]["post"]["requestBody"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/CaptionRequest"
    }


@pytest.mark.parametrize(
    "path,body,field",
    [
        ("/v1/generate", {"text": "a person walks", "rank": "yes"}, "rank"),
        ("/v1/generate", {"text": "a person walks", "rank": 1}, "rank"),
        ("/v1/inpaint", {"text": "a person walks", "joints": _joints(), "keep": [[0, 8]], "align": "yes"}, "align"),
        ("/v1/inpaint", {"text": "a person walks", "joints": _joints(), "keep": [[0, 8]], "align": 0}, "align"),
    ],
)
def test_rank_and_align_are_strict_booleans(service, path, body, field):
    status, answer = service.call(path, body)
    assert status == 422 and answer["error"].startswith(f"{field}:") and "boolean" in answer["error"], answer


def test_keep_means_what_its_description_says(service):
    """Keep ranges are [start, end) of the input's first T - 1 frames: [[0, T - 1]] continues a
    T-frame input; [[0, T]] is refused, saying so."""
    joints = _joints(30)
    status, body = service.call(
        "/v1/inpaint", {"text": "a person walks", "joints": joints, "keep": [[0, 29]], "frames": 60}
    )
    assert status == 200 and body["frames"] == 60, body
    status, answer = service.call(
        "/v1/inpaint", {"text": "a person walks", "joints": joints, "keep": [[0, 30]], "frames": 60}
    )
    assert status == 422 and answer["error"].startswith("keep: range 0 ends at frame 30"), answer
    status, answer = service.call("/v1/inpaint", {"text": "a", "joints": _joints(197 - 1), "keep": [[0, 196]]})
    assert status == 422 and "<= 195" in answer["error"], answer


@pytest.mark.parametrize(
    "path,body",
    [
        ("/v1/inpaint", {"text": "a person walks", "joints": _joints(30), "keep": [[0, 30]], "frames": 60}),
        ("/v1/inpaint", {"text": "a person walks", "joints": _joints(30), "keep": [[1, 3]]}),
        ("/v1/inpaint", {"text": "a person walks", "joints": _joints(30), "keep": [[8, 4]]}),
        ("/v1/generate", {"text": "\u0000"}),
        ("/v1/search", {"library": "x", "joints": [[[0, 0, 0]] * 21] * 30}),
        ("/v1/caption", {"features": [[0.0] * 10] * 20}),
    ],
)
def test_no_message_repeats_its_field_name(service, path, body):
    status, answer = service.call(path, body)
    assert status == 422, answer
    for part in answer["error"].split("; "):
        field, _, message = part.partition(": ")
        name = field.rsplit(".", 1)[-1]
        assert not re.match(rf"{re.escape(name)}\b", message), answer["error"]


@pytest.mark.parametrize(
    "host,allowed",
    [
        ("127.0.0.1", True),
        ("localhost:8080", True),
        ("[::1]:1", True),
        ("LOCALHOST", True),
        ("evil.example", False),
        ("127.0.0.1.evil.example", False),
        ("localhost:80x", False),
        ("192.168.1.5:80", False),
    ],
)
def test_only_loopback_host_headers_are_served(service, host, allowed):
    import http.client

    connection = http.client.HTTPConnection("127.0.0.1", service.port, timeout=30)
    try:
        connection.putrequest("GET", "/v1/health", skip_host=True)
        connection.putheader("Host", host)
        connection.putheader("Authorization", f"Bearer {service.token}")
        connection.endheaders()
        response = connection.getresponse()
        answer = json.loads(response.read())
    finally:
        connection.close()
    if allowed:
        assert response.status == 200, answer
    else:
        assert response.status == 403 and answer["detail"].startswith("host:"), answer


def test_a_retried_library_add_whose_first_attempt_committed_succeeds(service):
    assert service.call("/v1/libraries", {"name": "retried"})[0] == 201
    motions = {"motions": [{"id": "take", "joints": _joints(20, seed=4), "captions": ["a take"], "tags": ["b"]}]}
    assert service.call("/v1/libraries/retried/motions", motions) == (200, {"name": "retried", "count": 1})
    assert service.call("/v1/libraries/retried/motions", motions) == (200, {"name": "retried", "count": 1})
    changed = {"motions": [{**motions["motions"][0], "captions": ["another"]}]}
    status, answer = service.call("/v1/libraries/retried/motions", changed)
    assert status == 409 and "already in the library" in answer["detail"]


# -- issue #36 item 7: a folder of BVH files indexed through the service ----------------------------------
def _bvh_folder(folder: Path, frames=(60, 40)) -> Path:
    from backend.motion.bvh import write_bvh
    from backend.motion.synthetic import random_motion

    folder.mkdir(parents=True)
    for index, count in enumerate(frames):
        write_bvh(folder / f"take{index}.bvh", random_motion("t2m", count, seed=index), position_channels="root")
    return folder


def _wait_indexed(service: Service, name: str) -> dict:
    for _ in range(600):
        status, state = service.call(f"/v1/libraries/{name}/bvh")
        assert status == 200, state
        if state["status"] != "running":
            return state
        time.sleep(0.1)
    raise AssertionError(f"still indexing: {state}")


def test_a_bvh_folder_is_indexed_in_the_background_and_captioned(service, files):
    root, _, _ = files
    folder = _bvh_folder(root / "mocap")
    times, stop = [], threading.Event()
    poller = threading.Thread(target=_slowest_health, args=(service, stop, times), daemon=True)
    poller.start()
    try:
        status, state = service.call("/v1/libraries/mocap/bvh", {"folder": str(folder)})
        assert status == 202 and state["status"] == "running" and state["folder"] == str(folder), state
        state = _wait_indexed(service, "mocap")
    finally:
        stop.set()
        poller.join(60)
    assert state["status"] == "done" and state["count"] == 2 and state["added"] == 2, state
    assert max(times) < 1.0, times  # other requests are answered meanwhile
    status, hits = service.call("/v1/search", {"text": "a person walks", "library": "mocap", "k": 2})
    assert status == 200 and {h["id"] for h in hits["hits"]} == {"take0", "take1"}
    assert all(h["caption"] for h in hits["hits"])  # captioned by the bundle's captioner
    status, motion = service.call("/v1/libraries/mocap/motions/take1")
    assert status == 200 and motion["frames"] == 40
    manifest = json.loads((root / "libraries" / "mocap" / "manifest.json").read_text())
    assert manifest["root"]["path"] == str(folder.resolve())
    # again, with one more take: only that one is added
    from backend.motion.bvh import write_bvh
    from backend.motion.synthetic import random_motion

    write_bvh(folder / "take2.bvh", random_motion("t2m", 30, seed=9), position_channels="root")
    assert service.call("/v1/libraries/mocap/bvh", {"folder": str(folder)})[0] == 202
    state = _wait_indexed(service, "mocap")
    assert state["status"] == "done" and (state["added"], state["count"]) == (1, 3), state
    outside = _bvh_folder(root / "elsewhere", frames=(30,))
    assert service.call("/v1/libraries/mocap/bvh", {"folder": str(outside)})[0] == 202
    state = _wait_indexed(service, "mocap")
    assert state["status"] == "failed" and "outside library 'mocap''s indexed root" in state["error"], state


def test_a_bvh_folder_with_an_unknown_skeleton_fails_naming_the_file_and_its_joints(service, files):
    root, _, _ = files
    folder = _bvh_folder(root / "odd")
    (folder / "take1.bvh").write_text((folder / "take1.bvh").read_text().replace("L_Elbow", "ElbowOfSorts"))
    assert service.call("/v1/libraries/odd/bvh", {"folder": str(folder)})[0] == 202
    state = _wait_indexed(service, "odd")
    assert state["status"] == "failed" and "take1.bvh: matches no known skeleton" in state["error"], state
    assert "lacks L_Elbow" in state["error"] and "odd" not in service.call("/v1/libraries")[1]["libraries"]


@pytest.mark.parametrize(
    "body,words",
    [
        ({"folder": "relative/path"}, "absolute path"),
        ({"folder": "/no/such/folder"}, "not a folder"),
        ({"folder": "/tmp", "replace": "yes"}, "boolean"),
    ],
)
def test_a_bad_bvh_folder_request_is_422(service, body, words):
    status, answer = service.call("/v1/libraries/x/bvh", body)
    assert status == 422 and words in answer["error"], answer


def test_indexing_a_bvh_folder_can_be_cancelled_and_writes_nothing(service, files):
    root, _, _ = files
    folder = _bvh_folder(root / "many", frames=tuple([196] * 24))
    assert service.call("/v1/libraries/many/bvh", {"folder": str(folder)})[0] == 202
    status, state = service.call("/v1/libraries/many/bvh", method="DELETE")
    assert status == 200 and state["status"] == "cancelled", state  # 24 takes to caption: far from done
    assert "many" not in service.call("/v1/libraries")[1]["libraries"]
    assert service.call("/v1/libraries/nothing/bvh")[0] == 404


# -- item 9: the list format, written in C from the array ----------------------------------------------------
def test_the_list_format_carries_every_number_rounded_to_a_hundredth_of_a_millimetre():
    from backend.service.answers import joints_json

    rng = np.random.default_rng(0)
    for shape in ((196, 22, 3), (1, 1, 3), (2, 22, 3), (40, 5, 3), (197, 22, 3), (6000, 22, 3)):
        joints = (rng.normal(scale=2.0, size=shape)).astype(np.float32)
        joints.flat[0], joints.flat[-1] = 0.0, -1e-7  # a zero, and a number that rounds to (minus) zero
        parsed = np.array(json.loads(joints_json(joints)), dtype=np.float64)
        assert parsed.shape == shape
        assert np.array_equal(parsed, np.round(joints.astype(np.float64), 5))
    assert joints_json(np.full((1, 1, 3), 0.01234, dtype=np.float32)) == "[[[0.01234,0.01234,0.01234]]]"
    broken = np.zeros((3, 22, 3), dtype=np.float32)
    broken[1, 4, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        joints_json(broken)
