"""The client's base64 joints decoding (no backend process): the numpy and the standard-library
decoders give the same numbers, bit for bit, as the server's encoder was given; malformed samples are
BackendErrors naming the sample; list-format answers pass through. And what its requests carry."""

import base64
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis.extra import numpy as hnp

from lamp_blender import client


def _encode(joints: np.ndarray) -> tuple[str, list[int]]:
    """What the server sends (backend.service.answers.joints_base64 when it imports, else the same recipe)."""
    try:
        from backend.service.answers import joints_base64
    except ImportError:  # an environment without the backend's web stack
        array = np.ascontiguousarray(joints, dtype="<f4")
        return base64.b64encode(array.tobytes()).decode("ascii"), list(array.shape)
    return joints_base64(joints)


def _both(data: str, shape, monkeypatch) -> tuple[np.ndarray, list]:
    with_numpy = client.decode_joints(data, shape)
    with monkeypatch.context() as patch:
        patch.setattr(client, "numpy", None)  # as in a Blender without numpy
        with_stdlib = client.decode_joints(data, shape)
    return with_numpy, with_stdlib


def _bits(values) -> bytes:
    """float32 bit patterns (so NaN, -0.0 and infinities compare exactly)."""
    flat = np.asarray(values, dtype=np.float64).ravel()
    return struct.pack(f"<{len(flat)}f", *flat)


def test_both_decoders_return_the_encoded_joints(monkeypatch):
    joints = np.random.default_rng(0).normal(scale=1.5, size=(40, 22, 3)).astype(np.float32)
    data, shape = _encode(joints)
    with_numpy, with_stdlib = _both(data, shape, monkeypatch)
    assert isinstance(with_numpy, np.ndarray) and with_numpy.dtype == np.float32 and with_numpy.shape == (40, 22, 3)
    assert with_numpy.flags.writeable
    assert isinstance(with_stdlib, list) and len(with_stdlib) == 40
    assert all(len(frame) == 22 and all(len(point) == 3 for point in frame) for frame in with_stdlib)
    assert all(isinstance(v, float) for frame in with_stdlib for point in frame for v in point)
    assert np.array_equal(with_numpy, joints)
    assert np.array_equal(np.asarray(with_stdlib, dtype=np.float32), joints)


def test_special_values_survive_both_decoders(monkeypatch):
    specials = [0.0, -0.0, math.inf, -math.inf, math.nan, 1e-45, -3.4e38, 3.4028235e38, 1.17549435e-38]
    joints = np.resize(np.array(specials, dtype=np.float32), (6, 22, 3))
    data, shape = _encode(joints)
    with_numpy, with_stdlib = _both(data, shape, monkeypatch)
    assert _bits(with_numpy) == _bits(with_stdlib) == joints.astype("<f4").tobytes()


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=9).map(lambda s: (*s, 3))))
def test_decoders_agree_on_any_float32_joints(joints):
    data, shape = _encode(joints)
    with_numpy = client.decode_joints(data, shape)
    with_stdlib = client._joints_with_stdlib(base64.b64decode(data), tuple(shape))
    assert _bits(with_numpy) == _bits(with_stdlib) == np.ascontiguousarray(joints, dtype="<f4").tobytes()


@pytest.mark.parametrize(
    "data, shape, message",
    [
        ("AAAA", [1, 1, 3], "3 bytes of joints for shape [1, 1, 3]"),
        ("not base64!", [1, 1, 3], "not base64"),
        (base64.b64encode(bytes(12)).decode(), [1, 1], "three positive integers"),
        (base64.b64encode(bytes(12)).decode(), [1, 1.0, 3], "three positive integers"),
        (base64.b64encode(bytes(12)).decode(), [0, 1, 3], "three positive integers"),
        (base64.b64encode(bytes(12)).decode(), None, "three positive integers"),
        (base64.b64encode(bytes(12)).decode(), [1, 3, 1], "3-D points"),
    ],
)
def test_malformed_joints_raise_value_errors(data, shape, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        client.decode_joints(data, shape)


def test_answers_are_decoded_in_place_and_bad_samples_named():
    good, shape = _encode(np.ones((4, 22, 3), dtype=np.float32))
    answer = {
        "fps": 20.0,
        "frames": 4,
        "joints_format": "base64",
        "samples": [{"seed": 7, "joints": good, "shape": shape}],
    }
    decoded = client.decode_generation("/generate", answer)
    assert set(decoded) == {"fps", "frames", "samples"} and set(decoded["samples"][0]) == {"seed", "joints"}
    assert np.array_equal(decoded["samples"][0]["joints"], np.ones((4, 22, 3)))

    listed = {"samples": [{"seed": 0, "joints": [[[0.5, 0.25, 0.0]] * 22] * 4}]}
    assert client.decode_generation("/inpaint", {**listed})["samples"] == listed["samples"]

    bad = {"samples": [{"seed": 0, "joints": good, "shape": shape}, {"seed": 1, "joints": good, "shape": [5, 22, 3]}]}
    with pytest.raises(client.BackendError, match=r"malformed joints for /inpaint \(sample 1\)"):
        client.decode_generation("/inpaint", bad)
    with pytest.raises(client.BackendError, match="without samples"):
        client.decode_generation("/generate", {"fps": 20})


def test_generate_and_inpaint_always_say_whether_to_lock_the_feet(monkeypatch):
    sent = []

    def request(self, method, path, body=None, timeout=None):
        sent.append((path, body))
        return {"samples": [{"seed": 0, "joints": [[[0.0, 0.0, 0.0]] * 22] * 2}]}

    monkeypatch.setattr(client.BackendClient, "request", request)
    backend = client.BackendClient(port=1, token="t")
    backend.generate("a person walks")
    backend.generate("a person walks", foot_lock=False)
    backend.inpaint("a person walks", [[[0.0, 0.0, 0.0]] * 22] * 8, [(0, 4)])
    backend.inpaint("a person walks", [[[0.0, 0.0, 0.0]] * 22] * 8, [(0, 4)], foot_lock=False)
    assert [(path, body["foot_lock"]) for path, body in sent] == [
        ("/generate", True),
        ("/generate", False),
        ("/inpaint", True),
        ("/inpaint", False),
    ]


def test_library_adds_go_in_batches_the_backend_takes_and_a_lost_answer_is_sent_again(monkeypatch):
    sent, lost = [], [True]

    def request(self, method, path, body=None, timeout=None):
        sent.append((method, path, [m["id"] for m in body["motions"]]))
        if len(sent) == 2 and lost[0]:  # the second batch is committed, but its answer never comes
            lost[0] = False
            raise client.BackendUnreachable("the backend stopped answering during /libraries/x/motions")
        return {"name": "x", "count": sum(len(ids) for _, _, ids in sent)}

    monkeypatch.setattr(client.BackendClient, "request", request)
    monkeypatch.setattr(client.time, "sleep", lambda seconds: None)
    motions = [{"id": f"m{i}", "joints": [[[0.0, 0.0, 0.0]] * 22] * 5, "captions": [], "tags": []} for i in range(40)]
    client.BackendClient(port=1, token="t").add_motions("x", motions)
    assert [len(ids) for _, _, ids in sent] == [16, 16, 16, 8]  # the second batch twice: the backend accepts it
    assert sent[1][2] == sent[2][2] and all(path == "/libraries/x/motions" for _, path, _ in sent)


def test_indexing_a_bvh_folder_polls_reports_and_cancels(monkeypatch):
    states = iter(
        [
            {"status": "running", "stage": "reading", "done": 0, "total": 3},
            {"status": "running", "stage": "captioning", "done": 1, "total": 3},
            {"status": "done", "stage": "done", "done": 3, "total": 3, "count": 3, "added": 3},
        ]
    )
    calls = []

    def request(self, method, path, body=None, timeout=None):
        calls.append((method, path, body))
        if method == "DELETE":
            return {"status": "cancelled"}
        return next(states)

    monkeypatch.setattr(client.BackendClient, "request", request)
    monkeypatch.setattr(client.time, "sleep", lambda seconds: None)
    backend, seen = client.BackendClient(port=1, token="t"), []
    assert backend.index_bvh_folder("lib", "/takes", progress=seen.append)["added"] == 3
    assert calls[0] == ("POST", "/libraries/lib/bvh", {"folder": "/takes", "replace": False})
    assert [s["stage"] for s in seen] == ["reading", "captioning", "done"]
    states = iter([{"status": "running", "stage": "reading", "done": 0, "total": 3}])
    calls.clear()
    assert backend.index_bvh_folder("lib", "/takes", cancelled=lambda: True)["status"] == "cancelled"
    assert [c[0] for c in calls] == ["POST", "DELETE"]
    states = iter([{"status": "failed", "error": "/takes/a.bvh: matches no known skeleton: t2m lacks L_Elbow"}])
    with pytest.raises(client.BackendError, match=r"a\.bvh: matches no known skeleton: t2m lacks L_Elbow"):
        backend.index_bvh_folder("lib", "/takes")
