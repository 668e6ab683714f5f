"""The Follow Path sub-panel: a curve sampled in world space, sent as the backend's path, and ONE
action keyed on the armature; progress, cancel and failures that leave the file as it was.

Most tests answer the operator with a fake backend (a client that returns known joints placed on
the path it was sent): they run wherever bpy does, Blender 4.2 included (run_tests' bpy42 list),
and check what is sent and where every frame lands. The last ones run the real backend (the tiny
random bundle, whose noise travels at ~2.5 m/s: enough to be warped onto a path)."""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import path_motion, retarget
from lamp_blender.client import BackendError
from tests.lamp_blender.fake_backend import RIG_SKELETON, install_fake_backend, recorded_jobs


def _snapshot(bpy):
    scene = bpy.context.scene
    return (
        sorted(bpy.data.objects.keys()),
        sorted(bpy.data.actions.keys()),
        sorted(bpy.data.armatures.keys()),
        sorted(bpy.data.curves.keys()),
        sorted(bpy.data.meshes.keys()),
        scene.render.fps,
        scene.frame_start,
        scene.frame_end,
        [
            o.animation_data.action.name if o.animation_data and o.animation_data.action else None
            for o in bpy.data.objects
        ],
    )


def _on_path(points: np.ndarray, frames: int, seed: int) -> np.ndarray:
    """Rig-rigid joints whose pelvis goes along `points` (Y up) from the first to the last."""
    joints = random_motion(RIG_SKELETON, frames, seed=seed)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[:, [0, 2]], axis=0), axis=1))])
    at = np.linspace(0.0, arc[-1], frames)
    track = np.stack([np.interp(at, arc, points[:, 0]), np.interp(at, arc, points[:, 2])], axis=-1)
    joints[:, :, 0] += track[:, 0, None] - joints[:, :1, 0]
    joints[:, :, 2] += track[:, 1, None] - joints[:, :1, 2]
    return joints.astype(np.float32)


class FakeClient:
    """Answers `follow_path` as the backend would, with known joints on the path; records what it was asked."""

    def __init__(self, on_progress=None, fail: Exception | None = None, steps: int = 3):
        self.calls, self.on_progress, self.fail, self.steps = [], on_progress, fail, steps

    def follow_path(
        self, text, points, seed=0, guidance=None, iterations=None, foot_lock=True, progress=None, cancelled=None
    ):
        points = np.asarray(points, dtype=np.float64)
        self.calls.append(
            {
                "text": text,
                "points": points,
                "seed": seed,
                "guidance": guidance,
                "iterations": iterations,
                "foot_lock": foot_lock,
            }
        )
        for done in range(self.steps + 1):
            if progress is not None:
                progress({"done": done, "total": self.steps})
            if self.on_progress is not None:
                self.on_progress(done)
            if cancelled is not None and cancelled():
                return None  # (the real client cancels the backend's job here)
        if self.fail is not None:
            raise self.fail
        length = float(np.sum(np.linalg.norm(np.diff(points[:, [0, 2]], axis=0), axis=1)))
        frames = int(round(length / 1.25 * 20))
        return {
            "fps": 20.0,
            "frames": frames,
            "text": text,
            "guidance": 4.0,
            "iterations": 10,
            "foot_lock": foot_lock,
            "path_length": length,
            "speed": 1.25,
            "seconds": frames / 20 * 1.2,
            "reached_end": True,
            "samples": [{"seed": seed, "joints": _on_path(points, frames, seed)}],
        }


@pytest.fixture
def fake_backend(monkeypatch):
    return install_fake_backend(monkeypatch, FakeClient())


def s_curve(bpy, name="Path", location=(0.0, 0.0, 0.0), kind="BEZIER"):
    """An S on the ground, 8 m along +Y, as a Bezier (auto handles) or NURBS curve object."""
    data = bpy.data.curves.new(name, "CURVE")
    data.dimensions = "3D"
    ys = np.linspace(0.0, 8.0, 9)
    xs = 1.5 * np.sin(2 * np.pi * ys / 8.0)
    spline = data.splines.new(kind)
    if kind == "BEZIER":
        spline.bezier_points.add(len(ys) - 1)
        for point, x, y in zip(spline.bezier_points, xs, ys):
            point.co = (x, y, 0.0)
            point.handle_left_type = point.handle_right_type = "AUTO"
    else:
        spline.points.add(len(ys) - 1)
        for point, x, y in zip(spline.points, xs, ys):
            point.co = (x, y, 0.0, 1.0)
        spline.use_endpoint_u, spline.order_u = True, 4
    obj = bpy.data.objects.new(name, data)
    obj.location = location
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()  # (the view layer selects a new object only once it has synced it)
    return obj


def _select(bpy, *objects, active=None):
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj in objects)
    bpy.context.view_layer.objects.active = active or objects[0]


# -- sampling the curve ----------------------------------------------------------------------------------
def test_a_bezier_circle_is_sampled_in_world_space_closed_and_the_file_is_unchanged(bpy):
    bpy.ops.curve.primitive_bezier_circle_add(radius=2.0, location=(1.0, -2.0, 0.5))
    circle = bpy.context.active_object
    circle.rotation_euler = (0.0, 0.0, math.radians(30))
    circle.scale = (1.5, 1.5, 1.5)
    circle.data.bevel_depth = 0.2  # a tube: its centre line is still the path
    bpy.context.view_layer.update()
    before = _snapshot(bpy)
    world = path_motion.curve_world_points(bpy.context, circle)
    assert _snapshot(bpy) == before  # the temporary copy is gone again
    radius = np.linalg.norm(world[:, :2] - np.array([1.0, -2.0]), axis=1)
    assert np.abs(radius - 3.0).max() < 0.01 and np.allclose(world[:, 2], 0.5)  # 2 m x 1.5, at its height
    np.testing.assert_allclose(world[0], world[-1])  # cyclic: closed
    # its first point is the first control point's, moved by the object's matrix
    first = np.array(circle.matrix_world) @ np.array([*circle.data.splines[0].bezier_points[0].co, 1.0])
    np.testing.assert_allclose(world[0], first[:3], atol=1e-5)
    sent = path_motion.checked_path(world, origin=(1.0, -2.0, 0.0))
    gaps = np.linalg.norm(np.diff(sent, axis=0), axis=1)
    assert np.allclose(gaps, gaps[0], rtol=0.05) and gaps[0] <= path_motion.SPACING_M + 1e-9
    assert path_motion.ground_length(world) == pytest.approx(2 * np.pi * 3.0, rel=2e-3)


def test_a_nurbs_path_goes_from_its_first_point_to_its_last(bpy):
    nurbs = s_curve(bpy, kind="NURBS", location=(0.0, 0.0, 0.0))
    world = path_motion.curve_world_points(bpy.context, nurbs)
    assert np.allclose(world[0], (0, 0, 0), atol=1e-6) and np.allclose(world[-1], (0, 8, 0), atol=1e-6)  # endpoint
    assert np.all(np.diff(world[:, 1]) > 0)  # in order along the S


def test_the_backend_frame_is_y_up_relative_to_the_armature():
    world = np.array([[1.0, 2.0, 0.0], [1.0, 5.0, 0.0], [4.0, 5.0, 0.0]])
    sent = path_motion.checked_path(world, origin=(1.0, 2.0, 0.0))
    np.testing.assert_allclose(sent[0], (0.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(sent[-1], (3.0, 0.0, -3.0), atol=1e-12)  # +Y in Blender is -Z in the joints
    np.testing.assert_allclose(retarget.z_up_from_y_up(sent) + (1.0, 2.0, 0.0), path_motion.resample(world))
    assert len(path_motion.resample(np.array([[0, 0, 0], [0, 2000.0, 0]]))) == path_motion.MAX_POINTS
    with pytest.raises(ValueError, match="at least 2 distinct points"):
        path_motion.checked_path([[1, 1, 0], [1, 1, 0]], (0, 0, 0))
    with pytest.raises(ValueError, match="straight up"):
        path_motion.checked_path([[1, 1, 0], [1, 1, 3]], (0, 0, 0))
    with pytest.raises(ValueError, match="1200.0 m long on the ground"):
        path_motion.checked_path([[0, 0, 0], [0, 1200, 0]], (0, 0, 0))


def test_batch_path_files_are_read_in_blenders_frame():
    points = path_motion.read_path_text("# an L\n0 0\n0, 3\n\n2 3\n")
    np.testing.assert_allclose(points, [[0, 0, 0], [0, 3, 0], [2, 3, 0]])
    assert path_motion.read_path_text("0 0 1\n0 3 1\n").shape == (2, 3)
    for bad, words in (
        ("0 0\n0 0 0\n", "line 2: 3 numbers, but line 1 has 2"),
        ("0 0\n0 y\n", "line 2: '0 y'"),
        ("0\n", "line 1: expected `x y` or `x y z`"),
        ("0 0\n", "1 point(s); a path needs at least 2"),
        ("0 0\ninf 0\n", "line 2: 'inf 0' holds NaN or inf"),
    ):
        with pytest.raises(ValueError) as raised:
            path_motion.read_path_text(bad)
        assert words in str(raised.value)


# -- the operator, against a fake backend -------------------------------------------------------------------
def test_poll_needs_an_armature_and_a_curve(bpy):
    from lamp_blender import path_ui

    assert not bpy.ops.lamp.follow_path.poll()
    curve = s_curve(bpy)
    _select(bpy, curve)
    assert not bpy.ops.lamp.follow_path.poll() and path_ui.path_curve(bpy.context) == curve
    bpy.ops.lamp.create_armature()
    armature = bpy.context.active_object
    assert not bpy.ops.lamp.follow_path.poll()  # the curve is no longer selected
    _select(bpy, armature, curve)
    assert bpy.ops.lamp.follow_path.poll()
    _select(bpy, curve)  # the armature as the Target instead of selected
    bpy.context.scene.lamp.target = armature
    assert bpy.ops.lamp.follow_path.poll() and path_ui.path_armature(bpy.context) == armature


def test_follow_path_keys_one_action_on_the_curve(bpy, fake_backend):
    from lamp_blender import rig

    bpy.context.scene.cursor.location = (2.0, 1.0, 0.0)
    bpy.ops.lamp.create_armature()
    armature = bpy.context.active_object
    curve = s_curve(bpy, name="S path", location=(2.0, 1.0, 0.0))
    _select(bpy, armature, curve)
    bpy.context.scene.lamp_path.prompt = "someone jogs"
    settings = bpy.context.scene.lamp
    settings.seed, settings.foot_lock = 5, False
    actions_before = set(bpy.data.actions.keys())
    assert bpy.ops.lamp.follow_path() == {"FINISHED"}
    (call,) = fake_backend.client.calls
    assert call["text"] == "someone jogs" and call["seed"] == 5 and call["foot_lock"] is False
    assert call["guidance"] is None  # the bundle's defaults
    world = path_motion.curve_world_points(bpy.context, curve)
    np.testing.assert_allclose(call["points"], path_motion.checked_path(world, (2.0, 1.0, 0.0)), atol=1e-9)
    np.testing.assert_allclose(call["points"][0], 0.0, atol=1e-9)  # the curve starts at the armature
    (name,) = set(bpy.data.actions.keys()) - actions_before  # ONE action
    action = bpy.data.actions[name]
    assert armature.animation_data.action == action and action.use_fake_user and name == "someone jogs"
    assert action["lamp_prompt"] == "someone jogs" and action["lamp_path_curve"] == "S path"
    assert action["lamp_path_length"] == pytest.approx(path_motion.ground_length(world), rel=1e-3)
    assert action["lamp_path_speed"] == 1.25 and bool(action["lamp_path_reached_end"]) is True
    assert action["lamp_seed"] == 5 and bool(action["lamp_foot_lock"]) is False and action["lamp_guidance"] == 4.0
    frames = int(action["lamp_frames"])
    scene = bpy.context.scene
    assert tuple(action.frame_range) == (1.0, float(frames)) and (scene.render.fps, scene.frame_end) == (20, frames)
    # the keys pose the rig as the answer: the pelvis goes along the curve in the world
    back = rig.read_joints(armature, action)
    sent = _on_path(call["points"], frames, 5)
    assert back.shape == sent.shape and np.abs(back - sent).max() < 1e-3
    pelvis_world = retarget.z_up_from_y_up(back[:, 0]) + np.array(armature.matrix_world.translation)
    nearest = np.min(np.linalg.norm(pelvis_world[:, None, :2] - world[None, :, :2], axis=-1), axis=1)
    assert nearest.max() < 0.05


def _ready(bpy):
    bpy.ops.lamp.create_armature()
    armature = bpy.context.active_object
    curve = s_curve(bpy)
    _select(bpy, armature, curve)
    return armature, curve


def test_progress_is_reported_per_step(bpy, fake_backend, monkeypatch):
    seen = recorded_jobs(monkeypatch)
    _ready(bpy)
    assert bpy.ops.lamp.follow_path() == {"FINISHED"}
    steps = [
        (message, fraction)
        for _, message, fraction in seen
        if message.startswith(("the speed probe", "segment", "finishing"))
    ]
    assert [m for m, _ in steps] == ["the speed probe", "segment 1 of 2", "segment 2 of 2", "finishing"]
    assert [f for _, f in steps] == pytest.approx([0.3, 0.5, 0.7, 0.9])


def test_cancel_mid_path_leaves_nothing_changed(bpy, fake_backend, monkeypatch):
    from lamp_blender.session import SESSION

    seen = recorded_jobs(monkeypatch)
    _ready(bpy)
    before = _snapshot(bpy)
    asked = []

    def cancel_after_the_probe(done):
        if done == 1:
            seen[-1][0].cancel()  # as the panel's Cancel button (or Esc) does
        asked.append(done)

    fake_backend.client = FakeClient(on_progress=cancel_after_the_probe)
    assert bpy.ops.lamp.follow_path() == {"CANCELLED"}
    assert asked == [0, 1] and _snapshot(bpy) == before and SESSION.job is None


def test_failures_are_reported_and_change_nothing(bpy, fake_backend):
    fake_backend.client = FakeClient(
        fail=BackendError("following the path failed: prompt: 'a person waves' travels at 0.00 m/s")
    )
    _ready(bpy)
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="travels at 0.00 m/s"):
        bpy.ops.lamp.follow_path()
    assert _snapshot(bpy) == before
    bpy.context.scene.lamp_path.prompt = "  "
    with pytest.raises(RuntimeError, match="the locomotion prompt is empty"):
        bpy.ops.lamp.follow_path()
    assert _snapshot(bpy) == before and len(fake_backend.client.calls) == 1


def test_the_path_panel_sits_under_text_to_motion_and_fits_the_sidebar(bpy):
    from lamp_blender import path_ui
    from tests.lamp_blender.test_panel_layout import Recorder, _assert_fits

    assert path_ui.LAMP_PT_path.bl_parent_id == "LAMP_PT_main" and hasattr(bpy.types, "LAMP_PT_path")
    for ready in (False, True):
        if ready:
            _ready(bpy)
        layout = Recorder()
        path_ui.LAMP_PT_path.draw(SimpleNamespace(layout=layout), bpy.context)
        _assert_fits(bpy, layout, "LAMP_PT_path")
        texts = layout.texts()
        assert ("Curve: Path" in texts) == ready and ("Select a curve" in texts) != ready
        assert ("Armature: LaMP_SMPL" in texts) == ready and "Seed, Foot Lock: above" in texts  # one line each


# -- the real backend (its fixtures skip where torch is missing: .venv-bpy42) ------------------------------
def test_follow_path_end_to_end_with_the_backend(bpy, backend_session):
    from backend.motion.path_follow import path_deviation
    from lamp_blender import rig

    armature, curve = _ready(bpy)
    bpy.context.scene.lamp.seed = 3
    assert bpy.ops.lamp.follow_path() == {"FINISHED"}
    action = armature.animation_data.action
    points = path_motion.checked_path(path_motion.curve_world_points(bpy.context, curve), (0.0, 0.0, 0.0))
    answer = backend_session.client.follow_path("a person walks", points, seed=3)
    expected = np.asarray(answer["samples"][0]["joints"])
    back = rig.read_joints(armature, action)
    assert back.shape == expected.shape and int(action["lamp_frames"]) == len(expected)
    assert np.abs(back[:, 0] - expected[:, 0]).max() < 1e-4  # the backend's root path, exactly
    assert path_deviation(back, points) < 0.1 and action["lamp_path_length"] == pytest.approx(answer["path_length"])


def test_cancel_mid_path_cancels_the_backends_job(bpy, backend_session, monkeypatch):
    from lamp_blender.client import BackendClient
    from lamp_blender.session import SESSION

    started, polled = [], threading.Event()
    original_start, original_state = BackendClient.start_path, BackendClient.path_state

    def start(self, *args, **kwargs):
        started.append(original_start(self, *args, **kwargs))
        return started[-1]

    def state(self, job_id):
        answer = original_state(self, job_id)
        if answer["done"] >= 2 and not polled.is_set():
            polled.set()
            SESSION.job.cancel()  # the user cancels once the probe and a segment are made
        return answer

    monkeypatch.setattr(BackendClient, "start_path", start)
    monkeypatch.setattr(BackendClient, "path_state", state)
    bpy.ops.lamp.create_armature()
    armature = bpy.context.active_object
    data = bpy.data.curves.new("Long", "CURVE")
    spline = data.splines.new("POLY")
    spline.points.add(3)
    for point, co in zip(spline.points, [(0, 0, 0, 1), (0, 300, 0, 1), (3, 300, 0, 1), (3, 0, 0, 1)]):
        point.co = co  # 603 m: ~260 s of the tiny bundle's motion, many segments
    long = bpy.data.objects.new("Long", data)
    bpy.context.scene.collection.objects.link(long)
    bpy.context.view_layer.update()
    _select(bpy, armature, long)
    before = _snapshot(bpy)
    assert bpy.ops.lamp.follow_path() == {"CANCELLED"}
    assert _snapshot(bpy) == before
    final = backend_session.client.path_state(started[0]["id"])
    assert final["status"] == "cancelled" and final["done"] < final["total"] and "result" not in final, final
