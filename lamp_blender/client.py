"""The HTTP client of the LaMP backend: standard library only (Blender's Python has no requests).

    client = BackendClient(port, token)
    client.generate("a person walks", seconds=4.0, samples=2)   # {fps, frames, samples: [{seed, joints}]}

Generated joints travel as base64 float32 ("joints_format": "base64": a third of the bytes of the
rounded number lists, and no parsing of 200k numbers); the client decodes them with numpy when Blender's
Python has it (a float32 (T, 22, 3) array), else with the standard library (nested lists of floats):
Debian's Blender has numpy only with python3-numpy.

Every failure becomes a BackendError whose message a user can act on (it is shown as an operator
report), never a urllib traceback. `status` is the HTTP status when the backend answered, else None.
"""

from __future__ import annotations

import base64
import binascii
import json
import socket
import struct
import time
import urllib.error
import urllib.request
from dataclasses import dataclass

try:
    import numpy
except ImportError:  # a Blender whose Python lacks numpy still gets joints, as lists
    numpy = None

NOT_RUNNING = "backend not running: start it in the LaMP preferences"
NO_CAPTIONING = "this bundle has no captioning stage (m2t): caption needs a bundle made with --m2t"
# What /v1/caption answers when the bundle (or the backend's version) cannot caption
NO_CAPTIONING_STATUSES = (404, 405, 409, 501)

# Long enough for 16 samples of 196 frames on a CPU; health checks are quick.
REQUEST_TIMEOUT_S = 600.0
HEALTH_TIMEOUT_S = 5.0
ADD_BATCH = 16  # motions per request to /libraries/{name}/motions: the most the backend takes in one
POLL_S = 0.5  # between progress polls of a long backend job


# The backend is on this machine: an http_proxy from the environment must never see its requests
# (nor the bearer token they carry).
_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))


class BackendError(Exception):
    """The backend could not answer the request (message says why and what to do)."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class BackendUnreachable(BackendError):
    """No answer at all: nothing listens, or the connection broke mid-request (the backend died)."""


class CaptioningUnavailable(BackendError):
    """The backend runs but cannot caption: its bundle has no m2t stage (or it has no /v1/caption)."""


@dataclass(frozen=True)
class BackendClient:
    port: int
    token: str
    host: str = "127.0.0.1"
    timeout: float = REQUEST_TIMEOUT_S

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/v1"

    def request(self, method: str, path: str, body: dict | None = None, timeout: float | None = None) -> dict:
        """JSON `body` to `path` (under /v1) -> the decoded JSON answer; BackendError otherwise."""
        data = None if body is None else json.dumps(body).encode("utf-8")
        headers = {"Authorization": f"Bearer {self.token}", "Accept": "application/json"}
        if data is not None:
            headers["Content-Type"] = "application/json"
        request = urllib.request.Request(self.base_url + path, data=data, headers=headers, method=method)
        try:
            with _DIRECT.open(request, timeout=self.timeout if timeout is None else timeout) as response:
                payload = response.read()
        except urllib.error.HTTPError as error:
            raise BackendError(_http_error_message(path, error.code, error.read()), error.code) from None
        except (socket.timeout, TimeoutError):
            raise BackendError(f"the backend did not answer {path} within {timeout or self.timeout:.0f} s") from None
        except urllib.error.URLError as error:
            reason = error.reason
            if isinstance(reason, ConnectionRefusedError):
                raise BackendUnreachable(NOT_RUNNING) from None
            if isinstance(reason, (socket.timeout, TimeoutError)):
                raise BackendError(
                    f"the backend did not answer {path} within {timeout or self.timeout:.0f} s"
                ) from None
            raise BackendUnreachable(f"cannot reach the backend ({reason}): {NOT_RUNNING}") from None
        except (ConnectionError, OSError, urllib.error.ContentTooShortError) as error:
            # http.client.RemoteDisconnected is a ConnectionResetError: the process went away mid-request
            raise BackendUnreachable(f"the backend stopped answering during {path} ({type(error).__name__})") from None
        try:
            return json.loads(payload)
        except ValueError:
            raise BackendError(f"the backend sent something that is not JSON for {path}") from None

    # -- endpoints (docs/design.md §4) ------------------------------------------------------------
    def health(self) -> dict:
        return self.request("GET", "/health", timeout=HEALTH_TIMEOUT_S)

    def generate(
        self,
        text: str,
        seconds: float | None = None,
        frames: int | None = None,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        samples: int = 1,
        rank: bool = False,
        foot_lock: bool = True,
    ) -> dict:
        """Every sample has its "match" (LaMP's match to the text) and the answer the bundle's calibrated
        "match_threshold" (None: uncalibrated); `rank`: the samples come best first by the match.
        `foot_lock`: the backend pins planted feet (its default); False leaves them as generated."""
        body = _without_none(
            text=text,
            seconds=seconds,
            frames=frames,
            seed=seed,
            guidance=guidance,
            iterations=iterations,
            samples=samples,
            rank=True if rank else None,
            foot_lock=bool(foot_lock),
            joints_format="base64",
        )
        return decode_generation("/generate", self.request("POST", "/generate", body))

    def inpaint(
        self,
        text: str,
        joints,
        keep: list[tuple[int, int]],
        frames: int | None = None,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        samples: int = 1,
        foot_lock: bool = True,
    ) -> dict:
        """Regenerate the frames of `joints` (T, 22, 3) outside the [start, end) ranges `keep`;
        `frames` (when longer than the input) extends the motion for a continuation; `foot_lock` as in
        `generate` (the kept frames are never locked)."""
        body = _without_none(
            text=text,
            joints=_as_list(joints),
            keep=[list(r) for r in keep],
            frames=frames,
            seed=seed,
            guidance=guidance,
            iterations=iterations,
            samples=samples,
            foot_lock=bool(foot_lock),
            joints_format="base64",
        )
        return decode_generation("/inpaint", self.request("POST", "/inpaint", body))

    def caption(self, joints) -> dict:
        """{captions: [...]} for joints (T, 22, 3); CaptioningUnavailable when the bundle cannot caption."""
        try:
            return self.request("POST", "/caption", {"joints": _as_list(joints)})
        except BackendError as error:
            if error.status == 409 and "cannot be used" in str(error):  # listed but damaged: say which file
                raise CaptioningUnavailable(f"the bundle's captioning stage is damaged: {error}", 409) from None
            if error.status in NO_CAPTIONING_STATUSES:
                raise CaptioningUnavailable(NO_CAPTIONING, error.status) from None
            raise

    def search(self, library: str, text: str | None = None, joints=None, k: int = 5) -> dict:
        body = _without_none(library=library, text=text, joints=None if joints is None else _as_list(joints), k=k)
        return self.request("POST", "/search", body)

    def libraries(self) -> list[str]:
        return list(self.request("GET", "/libraries").get("libraries", []))

    def create_library(self, name: str) -> dict:
        return self.request("POST", "/libraries", {"name": name})

    def library_motion(self, library: str, motion_id: str) -> dict:
        """{id, joints (T, 22, 3), captions} of one motion of a library (BackendError 404 for an unknown
        id, 409 when the motion's file cannot be read: the message names it)."""
        return self.request("GET", f"/libraries/{library}/motions/{motion_id}")

    def add_motions(self, library: str, motions: list[dict]) -> dict:
        """motions: [{id, joints (T, 22, 3), captions: [...], tags: [...]}], sent ADD_BATCH at a time
        (the most one request takes); the last answer {name, count}. A batch that was committed but
        whose answer was lost is simply sent again: the backend accepts motions it holds identically."""
        answer: dict = {}
        for start in range(0, len(motions), ADD_BATCH):
            body = {"motions": [{**m, "joints": _as_list(m["joints"])} for m in motions[start : start + ADD_BATCH]]}
            answer = self._retried("POST", f"/libraries/{library}/motions", body)
        return answer

    def delete_library(self, library: str) -> dict:
        """Remove a library (its copies of motions with it; files it indexed in place stay)."""
        return self.request("DELETE", f"/libraries/{library}")

    def start_bvh_folder(self, library: str, folder: str, replace: bool = False) -> dict:
        """Start indexing a folder of BVH files into `library` (made when missing): the job's state."""
        return self.request("POST", f"/libraries/{library}/bvh", {"folder": str(folder), "replace": bool(replace)})

    def bvh_folder_state(self, library: str) -> dict:
        """{status: running | done | failed | cancelled, stage, done, total, count, added, error}"""
        return self.request("GET", f"/libraries/{library}/bvh", timeout=HEALTH_TIMEOUT_S)

    def cancel_bvh_folder(self, library: str) -> dict:
        return self.request("DELETE", f"/libraries/{library}/bvh")

    def index_bvh_folder(
        self, library: str, folder: str, progress=None, cancelled=None, replace: bool = False, poll_s: float = POLL_S
    ) -> dict:
        """Index a folder of BVH files into `library` and wait for it: `progress(state)` after each
        poll; when `cancelled()` turns true the backend's indexing is cancelled (nothing is written)
        and its last state returned. BackendError with the backend's reason when it fails (a file
        of an unknown skeleton: the file and the joints it lacks)."""
        state = self.start_bvh_folder(library, folder, replace)
        while state.get("status") == "running":
            if cancelled is not None and cancelled():
                return self.cancel_bvh_folder(library)
            if progress is not None:
                progress(state)
            time.sleep(poll_s)
            state = self.bvh_folder_state(library)
        if progress is not None:
            progress(state)
        if state.get("status") == "failed":
            raise BackendError(f"indexing {folder} failed: {state.get('error') or 'no details'}")
        return state

    def start_sequence(
        self,
        segments,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        foot_lock: bool = True,
    ) -> dict:
        """Start making one motion of `segments` [(prompt, seconds), ...] in the backend: the job's state
        {id, status, done, total}."""
        body = _without_none(
            segments=[{"text": str(text), "seconds": float(seconds)} for text, seconds in segments],
            seed=seed,
            guidance=guidance,
            iterations=iterations,
            foot_lock=bool(foot_lock),
            joints_format="base64",
        )
        return self.request("POST", "/sequence/jobs", body)

    def sequence_state(self, job_id: str) -> dict:
        """{id, status: running | done | failed | cancelled, done, total, error, result (when done)}"""
        return self.request("GET", f"/sequence/jobs/{job_id}")

    def cancel_sequence(self, job_id: str) -> dict:
        return self.request("DELETE", f"/sequence/jobs/{job_id}")

    def sequence(
        self,
        segments,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        foot_lock: bool = True,
        progress=None,
        cancelled=None,
        poll_s: float = POLL_S,
    ) -> dict | None:
        """One continuous motion of `segments` [(prompt, seconds), ...] (the backend's POST /v1/sequence
        answer, decoded as `generate`'s: {fps, frames, segments: [{text, seconds, start, end}],
        samples: [{seed, joints}]}), waited for: `progress(state)` after each poll ({done, total}
        segments); when `cancelled()` turns true the backend's job is cancelled (it keeps nothing)
        and None returned, as it is when the backend's job was cancelled otherwise. BackendError with
        the backend's reason when it fails."""
        state = self.start_sequence(segments, seed=seed, guidance=guidance, iterations=iterations, foot_lock=foot_lock)
        while state.get("status") == "running":
            if cancelled is not None and cancelled():
                self.cancel_sequence(state["id"])
                return None
            if progress is not None:
                progress(state)
            time.sleep(poll_s)
            state = self.sequence_state(state["id"])
        if progress is not None:
            progress(state)
        if state.get("status") == "failed":
            raise BackendError(f"the sequence failed: {state.get('error') or 'no details'}")
        if state.get("status") != "done":
            return None
        return decode_generation("/sequence/jobs", state.get("result"))

    def start_path(
        self,
        text: str,
        points,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        foot_lock: bool = True,
    ) -> dict:
        """Start making locomotion for `text` along `points` [(x, z) | (x, y, z), ...] (Y up, metres: the
        backend's frame) in the backend: the job's state {id, status, done, total}."""
        body = _without_none(
            text=text,
            points=[[float(v) for v in point] for point in _as_list(points)],
            seed=seed,
            guidance=guidance,
            iterations=iterations,
            foot_lock=bool(foot_lock),
            joints_format="base64",
        )
        return self.request("POST", "/path/jobs", body)

    def path_state(self, job_id: str) -> dict:
        """{id, status: running | done | failed | cancelled, done, total, error, result (when done)}"""
        return self.request("GET", f"/path/jobs/{job_id}")

    def cancel_path(self, job_id: str) -> dict:
        return self.request("DELETE", f"/path/jobs/{job_id}")

    def follow_path(
        self,
        text: str,
        points,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        foot_lock: bool = True,
        progress=None,
        cancelled=None,
        poll_s: float = POLL_S,
    ) -> dict | None:
        """Locomotion for `text` along `points` (the backend's POST /v1/path answer, decoded as
        `generate`'s: {fps, frames, path_length, speed, seconds, reached_end, samples: [{seed, joints}]}),
        waited for: `progress(state)` after each poll ({done, total} steps: the speed probe, then each
        segment); when `cancelled()` turns true the backend's job is cancelled (it keeps nothing) and
        None returned, as it is when the job was cancelled otherwise. BackendError with the backend's
        reason when it fails (a prompt that does not travel, a path too long for 300 s of motion)."""
        state = self.start_path(text, points, seed=seed, guidance=guidance, iterations=iterations, foot_lock=foot_lock)
        while state.get("status") == "running":
            if cancelled is not None and cancelled():
                self.cancel_path(state["id"])
                return None
            if progress is not None:
                progress(state)
            time.sleep(poll_s)
            state = self.path_state(state["id"])
        if progress is not None:
            progress(state)
        if state.get("status") == "failed":
            raise BackendError(f"following the path failed: {state.get('error') or 'no details'}")
        if state.get("status") != "done":
            return None
        return decode_generation("/path/jobs", state.get("result"))

    def _retried(self, method: str, path: str, body: dict, attempts: int = 2) -> dict:
        """A request sent again once when the connection broke before its answer came (an idempotent
        one only)."""
        for attempt in range(attempts):
            try:
                return self.request(method, path, body)
            except BackendUnreachable:
                if attempt == attempts - 1:
                    raise
                time.sleep(0.5)
        raise AssertionError("unreachable")


def decode_generation(path: str, answer: dict) -> dict:
    """A /v1/generate, /v1/inpaint or /v1/sequence answer with every base64 sample decoded in place, so
    that callers see the list format's {seed, joints} whichever format came; BackendError naming the
    sample if malformed."""
    samples = answer.get("samples") if isinstance(answer, dict) else None
    if not isinstance(samples, list):
        raise BackendError(f"the backend answered {path} without samples")
    for index, sample in enumerate(samples):
        if not isinstance(sample, dict) or not isinstance(sample.get("joints"), str):
            continue  # already lists (the default format): nothing to decode
        try:
            sample["joints"] = decode_joints(sample["joints"], sample.pop("shape", None))
        except ValueError as error:
            raise BackendError(f"the backend sent malformed joints for {path} (sample {index}): {error}") from None
    answer.pop("joints_format", None)
    return answer


def decode_joints(data: str, shape):
    """base64 of little-endian float32 bytes (C order) + their shape [T, J, 3] -> the joints: a float32
    array of that shape with numpy, else nested lists of floats. ValueError if they do not fit."""
    raw, dims = _check_base64_joints(data, shape)
    return _joints_with_numpy(raw, dims) if numpy is not None else _joints_with_stdlib(raw, dims)


def _check_base64_joints(data: str, shape) -> tuple[bytes, tuple[int, int, int]]:
    if not (
        isinstance(shape, (list, tuple))
        and len(shape) == 3
        and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)
    ):
        raise ValueError(f"shape must be three positive integers [T, J, 3]; got {shape!r}")
    if shape[2] != 3:
        raise ValueError(f"joints must be 3-D points; got shape {list(shape)}")
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as error:
        raise ValueError(f"the joints are not base64 ({error})") from None
    expected = shape[0] * shape[1] * shape[2] * 4
    if len(raw) != expected:
        raise ValueError(f"{len(raw)} bytes of joints for shape {list(shape)} (float32 needs {expected})")
    return raw, (shape[0], shape[1], shape[2])


def _joints_with_numpy(raw: bytes, shape: tuple[int, int, int]):
    # bytearray: a writable array without a second copy (frombuffer of bytes is read-only)
    return numpy.frombuffer(bytearray(raw), dtype="<f4").reshape(shape).astype(numpy.float32, copy=False)


def _joints_with_stdlib(raw: bytes, shape: tuple[int, int, int]) -> list:
    frames, joints, _ = shape
    values = struct.unpack(f"<{len(raw) // 4}f", raw)  # "<": little-endian whatever the machine is
    per_frame = joints * 3
    return [
        [list(values[f * per_frame + j * 3 : f * per_frame + j * 3 + 3]) for j in range(joints)] for f in range(frames)
    ]


def _without_none(**fields) -> dict:
    return {k: v for k, v in fields.items() if v is not None}


def _as_list(array) -> list:
    return array.tolist() if hasattr(array, "tolist") else list(array)


def _http_error_message(path: str, status: int, payload: bytes) -> str:
    """One line from the backend's error body ({"error": ...} or FastAPI's {"detail": ...})."""
    try:
        body = json.loads(payload)
    except ValueError:
        body = {}
    message = body.get("error") if isinstance(body, dict) else None
    if not message and isinstance(body, dict):
        detail = body.get("detail")
        if isinstance(detail, list):
            message = "; ".join(str(d.get("msg", d)) if isinstance(d, dict) else str(d) for d in detail)
        elif detail:
            message = str(detail)
    if status == 401:
        return "the backend refused the token (another backend on that port?): restart it in the LaMP preferences"
    if status == 503:
        return f"the backend is not ready: {message or 'models are loading'}"
    return f"backend {path} failed ({status}): {message or 'no details'}"
