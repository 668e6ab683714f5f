"""The Sequence sub-panel: segments from timeline markers or the panel's list, one action made of the
backend's sequence, progress per segment, cancel and failures that leave the file as it was.

Most tests answer the operator with a fake backend (a client that returns a sequence made of known
joints): they run wherever bpy does, Blender 4.2 included (run_tests' bpy42 list), and check where
every frame and custom property lands. The last ones run the real backend (tiny random bundle)."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import sequence_motion
from lamp_blender.client import BackendError
from tests.lamp_blender.fake_backend import RIG_SKELETON, install_fake_backend, recorded_jobs


def _snapshot(bpy):
    scene = bpy.context.scene
    return (
        sorted(bpy.data.objects.keys()),
        sorted(bpy.data.actions.keys()),
        sorted(bpy.data.armatures.keys()),
        scene.render.fps,
        scene.frame_start,
        scene.frame_end,
        [(m.name, m.frame) for m in scene.timeline_markers],
        [
            o.animation_data.action.name if o.animation_data and o.animation_data.action else None
            for o in bpy.data.objects
        ],
    )


def _markers(bpy, marks, end: int, fps: int = 20):
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base, scene.frame_start, scene.frame_end = fps, 1.0, 1, end
    for name, frame in marks:
        scene.timeline_markers.new(name, frame=frame)


class FakeClient:
    """Answers `sequence` as the backend would, with known joints; records what it was asked."""

    def __init__(self, on_progress=None, fail: Exception | None = None, answer_edit=None):
        self.calls, self.on_progress, self.fail, self.answer_edit = [], on_progress, fail, answer_edit

    def sequence(self, segments, seed=0, guidance=None, iterations=None, foot_lock=True, progress=None, cancelled=None):
        self.calls.append(
            {
                "segments": list(segments),
                "seed": seed,
                "guidance": guidance,
                "iterations": iterations,
                "foot_lock": foot_lock,
            }
        )
        bounds = [0] + [int(round(t * 20)) for t in np.cumsum([s for _, s in segments])]
        for done in range(len(segments) + 1):
            if progress is not None:
                progress({"done": done, "total": len(segments)})
            if self.on_progress is not None:
                self.on_progress(done)
            if cancelled is not None and cancelled():
                return None  # (the real client cancels the backend's job here)
        if self.fail is not None:
            # a fresh copy: the module-level instance would keep this call's frames (and the Blender
            # data they hold) alive past Blender's exit, which bpy 4.2 crashes on at interpreter shutdown
            raise type(self.fail)(*self.fail.args)
        joints = random_motion(RIG_SKELETON, bounds[-1], seed=seed).astype(np.float32)
        answer = {
            "fps": 20.0,
            "frames": bounds[-1],
            "guidance": 4.0,
            "iterations": 10,
            "foot_lock": foot_lock,
            "segments": [
                {"text": text, "seconds": seconds, "start": a, "end": b}
                for (text, seconds), a, b in zip(segments, bounds[:-1], bounds[1:])
            ],
            "samples": [{"seed": seed, "joints": joints}],
        }
        return self.answer_edit(answer) if self.answer_edit else answer


@pytest.fixture
def fake_backend(monkeypatch):
    return install_fake_backend(monkeypatch, FakeClient())


def test_markers_name_the_segments_and_the_last_runs_to_the_scene_end(bpy):
    _markers(bpy, [("waves", 41), ("F_12", 12), ("a person walks forward", 1), ("sits down", 101)], end=160)
    segments, first = sequence_motion.marker_segments(bpy.context.scene)
    assert first == 1  # Blender's own F_12 is no prompt
    assert segments == [
        sequence_motion.Segment("a person walks forward", 2.0),
        sequence_motion.Segment("waves", 3.0),
        sequence_motion.Segment("sits down", 3.0),
    ]  # frames 101..160: 60 frames


@pytest.mark.parametrize(
    "marks,end,fps,words",
    [
        ([("walks", 1), ("waves", 5)], 100, 20, "marker 'walks' at frame 1: 0.20 s is shorter than the 0.4 s"),
        ([("walks", 1), ("waves", 91)], 95, 20, "marker 'waves' at frame 91: 0.25 s is shorter"),
        ([("walks", 1), ("waves", 1)], 100, 20, "share a frame"),
        ([("walks", 1), ("waves", 120)], 100, 20, "marker 'waves' at frame 120 lies past the scene's end (frame 100)"),
        ([("walks", 1)], 100, 24, "the scene plays at 24 fps: set it to 20 fps"),
        ([("walks", 1)], 6002, 20, "the segments last 300.1 s: a sequence lasts at most 300 s"),
    ],
)
def test_bad_markers_are_named(bpy, marks, end, fps, words):
    _markers(bpy, marks, end, fps)
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        sequence_motion.marker_segments(bpy.context.scene)


def test_list_rows_and_sequence_files_are_checked_like_the_backend_checks_them(bpy):
    from backend.sequence import read_sequence_file

    text = "# shot\n2.5\ta person walks forward\n\n1.55\ta person waves\n"
    assert [(s.prompt, s.seconds) for s in sequence_motion.read_sequence_text(text)] == [
        (s.text, s.seconds) for s in read_sequence_file(text)
    ]
    for bad, words in (
        ("2 walks", "line 1: expected seconds, a tab"),
        ("2\twalks\nx\twaves", "line 2: 'x' is not"),
        ("2\twalks\n0.1\twaves", "line 2: 0.10 s is shorter"),
        ("# none", "at least one segment"),
        ("2\twalks\n" * 65, "65 segments: a sequence has at most 64"),
        ("nan\twalks", "line 1: 'nan'"),
    ):
        with pytest.raises(ValueError, match=words):
            sequence_motion.read_sequence_text(bad)
    items = [SimpleNamespace(prompt="walks", seconds=2.0), SimpleNamespace(prompt="  ", seconds=2.0)]
    with pytest.raises(ValueError, match=r"row 2 \(''\): the prompt is empty"):
        sequence_motion.list_segments(items)
    with pytest.raises(ValueError, match="no segment: name prompts in timeline markers, or add rows"):
        sequence_motion.list_segments([])


def test_markers_make_one_action_from_the_first_marker_to_the_scene_end(bpy, fake_backend):
    from lamp_blender import rig

    bpy.ops.lamp.create_armature()
    obj = bpy.context.active_object
    _markers(bpy, [("a person walks forward", 11), ("a person waves", 51), ("a person sits down", 91)], end=150)
    settings = bpy.context.scene.lamp
    settings.seed, settings.foot_lock = 7, False
    actions_before = set(bpy.data.actions.keys())
    assert bpy.ops.lamp.generate_sequence() == {"FINISHED"}
    (call,) = fake_backend.client.calls
    assert call["segments"] == [("a person walks forward", 2.0), ("a person waves", 2.0), ("a person sits down", 3.0)]
    assert call["seed"] == 7 and call["foot_lock"] is False and call["guidance"] is None  # the bundle's defaults
    (name,) = set(bpy.data.actions.keys()) - actions_before  # ONE action
    action = bpy.data.actions[name]
    assert name == "a person walks forward (+2)" and obj.animation_data.action == action and action.use_fake_user
    assert tuple(action.frame_range) == (11.0, 150.0)  # first marker to the scene's end
    assert list(action["lamp_segment_prompts"]) == ["a person walks forward", "a person waves", "a person sits down"]
    assert list(action["lamp_segment_starts"]) == [11, 51, 91]  # on the markers
    assert list(action["lamp_segment_seconds"]) == pytest.approx([2.0, 2.0, 3.0])
    assert action["lamp_prompt"] == "a person walks forward, then a person waves, then a person sits down"
    assert action["lamp_seed"] == 7 and action["lamp_frames"] == 140 and action["lamp_sequence_source"] == "markers"
    assert bool(action["lamp_foot_lock"]) is False and action["lamp_guidance"] == 4.0
    scene = bpy.context.scene
    assert (scene.render.fps, scene.frame_start, scene.frame_end) == (20, 1, 150)  # the markers' scene kept
    # the motion on the rig is the answer's, frame by frame from the first marker
    sent = random_motion(RIG_SKELETON, 140, seed=7)
    back = rig.read_joints(obj, action)
    assert back.shape == (140, 22, 3) and np.abs(back - sent).max() < 1e-3


def test_the_list_makes_one_action_from_the_scene_start(bpy, fake_backend):
    bpy.context.scene.frame_start = 5
    for prompt, seconds in (("a person jumps", 1.5), ("a person claps", 2.25)):
        bpy.context.scene.lamp.prompt = prompt
        assert bpy.ops.lamp.sequence_add() == {"FINISHED"}
        bpy.context.scene.lamp_sequence.items[-1].seconds = seconds
    assert bpy.ops.lamp.generate_sequence() == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.name.startswith("LaMP_SMPL")  # no armature chosen: a new one
    action = obj.animation_data.action
    assert list(action["lamp_segment_starts"]) == [5, 35] and action["lamp_frames"] == 75  # 3.75 s
    assert tuple(action.frame_range) == (5.0, 79.0) and action["lamp_sequence_source"] == "list"
    scene = bpy.context.scene
    assert (scene.render.fps, scene.frame_start, scene.frame_end) == (20, 5, 79)
    # rows can be removed again
    bpy.context.scene.lamp_sequence.index = 0
    assert bpy.ops.lamp.sequence_remove() == {"FINISHED"}
    assert [i.prompt for i in bpy.context.scene.lamp_sequence.items] == ["a person claps"]


def test_progress_is_reported_per_segment(bpy, fake_backend, monkeypatch):
    seen = recorded_jobs(monkeypatch)
    _markers(bpy, [("walks", 1), ("waves", 41), ("sits", 81)], end=120)
    assert bpy.ops.lamp.generate_sequence() == {"FINISHED"}
    segments = [(message, fraction) for _, message, fraction in seen if message.startswith(("segment", "finishing"))]
    assert [message for message, _ in segments] == ["segment 1 of 3", "segment 2 of 3", "segment 3 of 3", "finishing"]
    fractions = [fraction for _, fraction in segments]
    assert fractions == pytest.approx([0.3, 0.5, 0.7, 0.9])


def test_cancel_mid_sequence_leaves_nothing_changed(bpy, fake_backend, monkeypatch):
    from lamp_blender.session import SESSION

    seen = recorded_jobs(monkeypatch)
    bpy.ops.lamp.create_armature()
    _markers(bpy, [("walks", 1), ("waves", 41), ("sits", 81)], end=120)
    before = _snapshot(bpy)
    asked = []

    def cancel_after_the_first(done):
        if done == 1:
            seen[-1][0].cancel()  # as the panel's Cancel button (or Esc) does
        asked.append(done)

    fake_backend.client = FakeClient(on_progress=cancel_after_the_first)
    assert bpy.ops.lamp.generate_sequence() == {"CANCELLED"}
    assert asked == [0, 1]  # the client stopped asking once cancelled
    assert _snapshot(bpy) == before and SESSION.job is None


@pytest.mark.parametrize(
    "client,words",
    [
        (FakeClient(fail=BackendError("the sequence failed: t2m: no t2m stage")), "no t2m stage"),
        (FakeClient(answer_edit=lambda a: {**a, "segments": a["segments"][:1]}), "do not cover its 120 frames"),
    ],
)
def test_failures_are_reported_and_change_nothing(bpy, fake_backend, client, words):
    fake_backend.client = client
    _markers(bpy, [("walks", 1), ("waves", 41)], end=120)
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match=words):
        bpy.ops.lamp.generate_sequence()
    assert _snapshot(bpy) == before


def test_bad_segments_are_reported_before_anything_is_sent(bpy, fake_backend):
    _markers(bpy, [("walks", 1), ("waves", 4)], end=120)
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="marker 'walks' at frame 1: 0.15 s is shorter"):
        bpy.ops.lamp.generate_sequence()
    bpy.context.scene.timeline_markers.clear()
    with pytest.raises(RuntimeError, match="no segment: name prompts in timeline markers"):
        bpy.ops.lamp.generate_sequence()
    assert fake_backend.client.calls == [] and _snapshot(bpy)[:6] == before[:6]


class _Layout:  # records what a panel draws; every other call is accepted
    def __init__(self):
        self.props, self.operators, self.labels, self.lists = [], [], [], []

    def prop(self, data, name, **kwargs):
        self.props.append(name)
        return self

    def operator(self, name, **kwargs):
        self.operators.append(name)
        return self

    def label(self, text="", **kwargs):
        self.labels.append(text)
        return self

    def template_list(self, *args, **kwargs):
        self.lists.append(args[0])
        return self

    def __getattr__(self, name):
        return lambda *args, **kwargs: self


def test_the_sequence_panel_sits_under_text_to_motion_and_shows_its_source(bpy):
    from lamp_blender import sequence_ui

    assert sequence_ui.LAMP_PT_sequence.bl_parent_id == "LAMP_PT_main"
    assert hasattr(bpy.types, "LAMP_PT_sequence")
    layout = _Layout()
    sequence_ui.LAMP_PT_sequence.draw(SimpleNamespace(layout=layout), bpy.context)
    assert layout.lists == ["LAMP_UL_sequence"]
    assert {"lamp.sequence_add", "lamp.sequence_remove", "lamp.generate_sequence"} <= set(layout.operators)
    _markers(bpy, [("a person walks", 1), ("a person waves", 41)], end=100)
    layout = _Layout()
    sequence_ui.LAMP_PT_sequence.draw(SimpleNamespace(layout=layout), bpy.context)
    assert layout.lists == [] and "lamp.generate_sequence" in layout.operators
    assert "2 prompt marker(s), frame 1 to 100" in layout.labels and "41: a person waves" in layout.labels


# -- the real backend (its fixtures skip where torch is missing: .venv-bpy42) ------------------------------
def test_markers_end_to_end_with_the_backend(bpy, backend_session):
    from lamp_blender import rig

    _markers(bpy, [("a person walks forward", 1), ("a person waves", 41), ("a person sits down", 72)], end=130)
    bpy.context.scene.lamp.seed = 3
    assert bpy.ops.lamp.generate_sequence() == {"FINISHED"}
    obj = bpy.context.active_object
    action = obj.animation_data.action
    assert tuple(action.frame_range) == (1.0, 130.0) and list(action["lamp_segment_starts"]) == [1, 41, 72]
    answer = backend_session.client.sequence(
        [("a person walks forward", 2.0), ("a person waves", 1.55), ("a person sits down", 2.95)], seed=3
    )
    assert [(s["start"], s["end"]) for s in answer["segments"]] == [(0, 40), (40, 71), (71, 130)]
    expected = np.asarray(answer["samples"][0]["joints"])
    back = rig.read_joints(obj, action)
    assert back.shape == expected.shape == (130, 22, 3)
    assert np.abs(back[:, 0] - expected[:, 0]).max() < 1e-4  # the backend's root path, exactly


def test_cancel_mid_sequence_cancels_the_backends_job(bpy, backend_session, monkeypatch):
    from lamp_blender.client import BackendClient
    from lamp_blender.session import SESSION

    started, polled = [], threading.Event()
    original_start, original_state = BackendClient.start_sequence, BackendClient.sequence_state

    def start(self, *args, **kwargs):
        started.append(original_start(self, *args, **kwargs))
        return started[-1]

    def state(self, job_id):
        answer = original_state(self, job_id)
        if answer["done"] >= 1 and not polled.is_set():
            polled.set()
            SESSION.job.cancel()  # the user cancels once the first segment is made (the job is set by now)
        return answer

    monkeypatch.setattr(BackendClient, "start_sequence", start)
    monkeypatch.setattr(BackendClient, "sequence_state", state)
    _markers(
        bpy, [("a person walks forward", 1)] + [(f"a person waves {i}", 1 + 92 * i) for i in range(1, 48)], end=4500
    )  # 48 segments, 225 s: many seconds on the tiny bundle
    before = _snapshot(bpy)
    assert bpy.ops.lamp.generate_sequence() == {"CANCELLED"}
    assert _snapshot(bpy) == before
    final = backend_session.client.sequence_state(started[0]["id"])
    assert final["status"] == "cancelled" and final["done"] < 48 and "result" not in final, final
