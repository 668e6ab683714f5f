"""The add-on's bounds (lamp_blender/limits.py) against the limits the backend serves on /v1/health:
the static ones (Blender fixes property ranges at registration) within the backend's own, so the two
cannot drift apart; and the check an operator makes before it sends a request, against a backend
that serves stricter limits (or none: an older backend)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from backend.service.routes.health import served_limits
from lamp_blender import backend_process, limits
from lamp_blender.headless import batch
from tests.lamp_blender.fake_backend import install_fake_backend


def test_the_static_bounds_are_the_backends_served_limits():
    served = served_limits()
    assert limits.MAX_FRAMES == served["max_frames"]
    assert limits.MAX_SECONDS == served["max_seconds"] == pytest.approx(limits.MAX_FRAMES / limits.FPS)
    assert limits.MAX_SAMPLES == served["max_samples"]
    assert limits.MAX_ITERATIONS == served["max_iterations"]
    assert 0 < limits.SOFT_MAX_GUIDANCE <= served["max_guidance"]
    assert limits.MAX_K == served["max_k"]
    assert limits.MAX_SEGMENTS == served["max_segments"]
    assert limits.MIN_SEGMENT_SECONDS == served["min_segment_seconds"]
    assert limits.MAX_TOTAL_SECONDS == served["max_sequence_seconds"]
    assert limits.SOFT_MAX_SEGMENT_SECONDS <= served["max_sequence_seconds"]
    assert limits.MAX_PATH_POINTS == served["max_path_points"]
    assert limits.MAX_PATH_METRES == served["max_path_metres"]
    # what the panel allows stays inside what the backend takes
    assert served["max_frames"] / limits.FPS >= limits.MIN_SECONDS > 0
    assert limits.MAX_CONTINUE_SECONDS * limits.FPS + 2 * limits.TOKEN_FRAMES <= served["max_frames"]
    assert limits.MIN_CONTINUE_SECONDS * limits.FPS >= limits.TOKEN_FRAMES


def test_the_rate_and_frames_are_the_backends():
    from backend.motion.skeleton import T2M
    from lamp_blender import motion_edit, skeleton_data

    assert limits.FPS == skeleton_data.FPS == T2M.fps
    assert motion_edit.TOKEN_FRAMES == limits.TOKEN_FRAMES


def test_the_panels_ranges_are_the_static_bounds(bpy):
    properties = bpy.context.scene.lamp.bl_rna.properties
    assert properties["seconds"].hard_min == pytest.approx(limits.MIN_SECONDS)
    assert properties["seconds"].hard_max == pytest.approx(limits.MAX_SECONDS)
    assert properties["samples"].hard_max == limits.MAX_SAMPLES
    assert properties["iterations"].hard_max == limits.MAX_ITERATIONS
    assert properties["guidance"].soft_max == pytest.approx(limits.SOFT_MAX_GUIDANCE)
    assert properties["continue_seconds"].hard_min == pytest.approx(limits.MIN_CONTINUE_SECONDS)
    assert properties["continue_seconds"].hard_max == pytest.approx(limits.MAX_CONTINUE_SECONDS)
    assert properties["k"].hard_max == limits.MAX_K
    from lamp_blender.sequence_ui import LampSequenceItem

    item = LampSequenceItem.bl_rna.properties["seconds"]
    assert item.hard_min == pytest.approx(limits.MIN_SEGMENT_SECONDS)
    assert item.hard_max == pytest.approx(limits.MAX_TOTAL_SECONDS)


def test_the_batch_checks_its_arguments_against_the_same_module(tmp_path, monkeypatch):
    def check(*arguments):
        batch.check_arguments(batch.build_parser().parse_args(["--out", str(tmp_path / "x.blend"), *arguments]))

    check("--seconds", str(limits.MAX_SECONDS), "--samples", str(limits.MAX_SAMPLES))
    with pytest.raises(batch.UsageError, match=r"--samples must be 1 to 16; got 17"):
        check("--samples", str(limits.MAX_SAMPLES + 1))
    monkeypatch.setattr(limits, "MAX_SAMPLES", 3)
    monkeypatch.setattr(limits, "MAX_SECONDS", 2.0)
    with pytest.raises(batch.UsageError, match=r"--samples must be 1 to 3; got 4"):
        check("--samples", "4")
    with pytest.raises(batch.UsageError, match=r"--seconds must be in \(0, 2\]; got 2.5"):
        check("--seconds", "2.5")


def test_check_served_names_the_field_and_both_numbers():
    asked = [limits.Asked("Samples", "max_samples", 12), limits.Asked("Segment seconds", "min_segment_seconds", 0.3)]
    limits.check_served(None, asked)  # an older backend serves none: nothing to check
    limits.check_served({}, asked)
    limits.check_served({"max_samples": 12, "min_segment_seconds": 0.3}, asked)  # at the limits: fine
    limits.check_served({"max_samples": "8", "min_segment_seconds": None}, asked)  # not numbers: not limits
    with pytest.raises(
        limits.LimitError, match=r"^Samples: 12, but the running backend takes at most 8 \(its max_samples\)"
    ):
        limits.check_served({"max_samples": 8}, asked)
    with pytest.raises(
        limits.LimitError, match=r"Segment seconds: 0.3, but .* takes at least 0.5 \(its min_segment_seconds\)"
    ):
        limits.check_served({"min_segment_seconds": 0.5}, asked)


def test_what_each_request_carries_is_asked():
    served = served_limits()
    options = {"guidance": 60.0, "iterations": None}
    asked = {a.limit: a.value for a in limits.generate_asked("a person walks", 9.8, 16, options)}
    assert asked == {"max_text_chars": 14, "max_samples": 16, "max_guidance": 60.0, "max_seconds": 9.8}
    with pytest.raises(limits.LimitError, match="Guidance: 60, but the running backend takes at most 50"):
        limits.check_served(served, limits.generate_asked("a person walks", 9.8, 16, options))
    limits.check_served(served, limits.generate_asked("a person walks", None, 16, {}))
    segments = [("walks", 0.4), ("waves", 299.6)]
    limits.check_served(served, limits.sequence_asked(segments, {}))
    with pytest.raises(limits.LimitError, match="the sequence's seconds: 300.5, but .* at most 300"):
        limits.check_served(served, limits.sequence_asked([*segments, ("sits", 0.5)], {}))
    with pytest.raises(limits.LimitError, match="the action's frames: 4, but .* at least 5"):
        limits.check_served(served, limits.motion_asked(4))


def test_a_started_process_keeps_the_limits_its_health_serves():
    class Client:
        def __init__(self, health):
            self.answer = health

        def health(self):
            return self.answer

    running = SimpleNamespace(poll=lambda: None)
    process = backend_process.BackendProcess(backend_process.BackendConfig(python=""))
    process._wait_until_loaded(running, Client({"status": "ready", "bundle": {}, "limits": {"max_samples": 4}}))
    assert process.served_limits == {"max_samples": 4}
    process._wait_until_loaded(running, Client({"status": "ready", "bundle": {}}))  # an older backend
    assert process.served_limits is None


def test_the_running_backend_serves_its_limits_to_the_process(backend_session):
    assert backend_session.served_limits == served_limits()


class RecordingClient:
    """Answers search with no hits and records every request that reaches it."""

    def __init__(self):
        self.calls = []

    def search(self, library, text=None, joints=None, k=5):
        self.calls.append(("search", library, text, k))
        return {"hits": [], "score_threshold": None, "close_match": None}

    def __getattr__(self, name):  # any other request reaching the backend is recorded, then fails the test
        def request(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            raise AssertionError(f"{name} reached the backend")

        return request


def _objects(bpy):
    return sorted(bpy.data.objects.keys()), sorted(bpy.data.actions.keys()), bpy.context.scene.render.fps


def test_a_search_is_sent_within_the_served_limits_and_refused_past_a_stricter_one(bpy, monkeypatch):
    fake = install_fake_backend(monkeypatch, RecordingClient(), served_limits=served_limits())
    settings = bpy.context.scene.lamp
    settings.library, settings.k, settings.search_text = "clips", 10, "a person walks"
    assert bpy.ops.lamp.search() == {"FINISHED"}
    fake.served_limits = None  # an older backend: sent unchecked
    assert bpy.ops.lamp.search() == {"FINISHED"}
    assert [c[0] for c in fake.client.calls] == ["search", "search"]
    fake.served_limits = {**served_limits(), "max_k": 5}
    with pytest.raises(RuntimeError, match=r"Results: 10, but the running backend takes at most 5 \(its max_k\)"):
        bpy.ops.lamp.search()
    fake.served_limits = {**served_limits(), "max_text_chars": 8}
    with pytest.raises(RuntimeError, match=r"the search text \(characters\): 14, but .* at most 8"):
        bpy.ops.lamp.search()
    assert len(fake.client.calls) == 2  # nothing more was sent


def test_generate_past_a_stricter_served_limit_sends_nothing_and_changes_nothing(bpy, monkeypatch):
    fake = install_fake_backend(monkeypatch, RecordingClient(), served_limits={**served_limits(), "max_samples": 2})
    settings = bpy.context.scene.lamp
    settings.prompt, settings.samples, settings.seconds = "a person walks", 4, 3.0
    before = _objects(bpy)
    with pytest.raises(RuntimeError, match=r"Samples: 4, but the running backend takes at most 2 \(its max_samples\)"):
        bpy.ops.lamp.generate()
    settings.samples, settings.use_bundle_defaults, settings.iterations = 1, False, 40
    fake.served_limits = {**served_limits(), "max_iterations": 20}
    with pytest.raises(RuntimeError, match=r"Iterations: 40, but the running backend takes at most 20"):
        bpy.ops.lamp.generate()
    fake.served_limits = {**served_limits(), "max_seconds": 2.0}
    with pytest.raises(RuntimeError, match=r"Seconds: 3, but the running backend takes at most 2 \(its max_seconds\)"):
        bpy.ops.lamp.generate()
    assert fake.client.calls == [] and _objects(bpy) == before


def test_a_sequence_past_a_stricter_served_limit_is_refused(bpy, monkeypatch):
    fake = install_fake_backend(monkeypatch, RecordingClient(), served_limits={**served_limits(), "max_segments": 2})
    scene = bpy.context.scene
    scene.render.fps, scene.frame_start, scene.frame_end = 20, 1, 120
    for name, frame in (("walks", 1), ("waves", 41), ("sits", 81)):
        scene.timeline_markers.new(name, frame=frame)
    with pytest.raises(
        RuntimeError, match=r"Segments: 3, but the running backend takes at most 2 \(its max_segments\)"
    ):
        bpy.ops.lamp.generate_sequence()
    assert fake.client.calls == []


def test_a_path_past_a_stricter_served_limit_is_refused(bpy, monkeypatch):
    fake = install_fake_backend(
        monkeypatch, RecordingClient(), served_limits={**served_limits(), "max_path_points": 100}
    )
    bpy.ops.lamp.create_armature()
    bpy.context.scene.lamp.target = bpy.context.active_object
    data = bpy.data.curves.new("Line", "CURVE")
    data.dimensions = "3D"
    spline = data.splines.new("POLY")
    spline.points.add(1)
    spline.points[0].co, spline.points[1].co = (0.0, 0.0, 0.0, 1.0), (0.0, 10.0, 0.0, 1.0)
    curve = bpy.data.objects.new("Line", data)
    bpy.context.scene.collection.objects.link(curve)
    for obj in bpy.context.scene.objects:
        obj.select_set(obj is curve)
    bpy.context.view_layer.objects.active = curve
    with pytest.raises(RuntimeError, match=r"the path's points: 201, but the running backend takes at most 100"):
        bpy.ops.lamp.follow_path()
    fake.served_limits = {**served_limits(), "max_path_metres": 5.0}
    with pytest.raises(
        RuntimeError, match=r"the path's length in metres: 10, but .* at most 5 \(its max_path_metres\)"
    ):
        bpy.ops.lamp.follow_path()
    assert fake.client.calls == []
