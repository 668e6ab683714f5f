"""The Sequence operator in a real Blender UI (Debian's Blender 3.4 under Xvfb): invoked from the sidebar it
returns at once (RUNNING_MODAL), the job's progress goes segment by segment while Blender keeps running
its timers, the one action appears when the answer is there; Cancel during a long sequence leaves the
file as it was."""

from __future__ import annotations

import sys

import pytest

from tests.lamp_blender.blender_ui import REPO, UI_PREAMBLE, needs_blender_ui, run_blender_ui

pytest.importorskip("torch", reason="the backend needs torch")
pytestmark = needs_blender_ui

SCRIPT = (
    UI_PREAMBLE
    + r"""
result.update({"polls": 0, "progress": [], "polls_cancel": 0})

def override():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    return dict(window=window, area=area, region=next(r for r in area.regions if r.type == "WINDOW"))

def markers(marks, end):
    scene = bpy.context.scene
    scene.timeline_markers.clear()
    scene.render.fps, scene.render.fps_base, scene.frame_start, scene.frame_end = 20, 1.0, 1, end
    for name, frame in marks:
        scene.timeline_markers.new(name, frame=frame)

@guarded
def start():
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    markers([("a person walks forward", 1), ("a person waves", 41), ("a person sits down", 81)], 130)
    with bpy.context.temp_override(**override()):
        result["invoke"] = sorted(bpy.ops.lamp.generate_sequence("INVOKE_DEFAULT"))
    result["busy_after_invoke"] = SESSION.busy
    result["actions_after_invoke"] = len(bpy.data.actions)
    bpy.app.timers.register(wait_made, first_interval=0.05)

@guarded
def wait_made():
    if SESSION.busy:
        result["polls"] += 1
        result["progress"].append(SESSION.job.message)
        return 0.05
    if not bpy.data.actions and result.setdefault("ticks_after_job", 0) < 50:  # applied at the next modal tick
        result["ticks_after_job"] += 1
        return 0.1
    result["actions"] = sorted(a.name for a in bpy.data.actions)
    action = bpy.data.actions[0]
    result["starts"] = list(action["lamp_segment_starts"])
    result["range"] = list(action.frame_range)
    result["fps"] = bpy.context.scene.render.fps
    # a long one (48 segments, 225 s), cancelled once its first segment is made
    markers([("a person walks forward", 1)] + [(f"a person waves {i}", 1 + 92 * i) for i in range(1, 48)], 4500)
    result["objects_before_cancel"] = sorted(o.name for o in bpy.data.objects)
    with bpy.context.temp_override(**override()):
        result["invoke_cancel"] = sorted(bpy.ops.lamp.generate_sequence("INVOKE_DEFAULT"))
    bpy.app.timers.register(wait_first_segment, first_interval=0.05)
    return None

@guarded
def wait_first_segment():
    if SESSION.busy and not SESSION.job.message.startswith(("segment 2", "segment 3")):
        return 0.05
    result["message_at_cancel"] = SESSION.job.message if SESSION.busy else None
    result["cancel"] = sorted(bpy.ops.lamp.cancel())
    bpy.app.timers.register(wait_cancelled, first_interval=0.1)
    return None

@guarded
def wait_cancelled():
    if SESSION.busy or result["polls_cancel"] < 3:  # a few modal timer ticks after the cancel
        result["polls_cancel"] += 1
        return 0.1
    result["actions_after_cancel"] = sorted(a.name for a in bpy.data.actions)
    result["objects_after_cancel"] = sorted(o.name for o in bpy.data.objects)
    finish()
    return None

bpy.app.timers.register(start, first_interval=1.0)
"""
)


def test_the_sequence_operator_runs_modal_with_progress_per_segment_and_cancels(tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    settings = {"repo": str(REPO), "python": sys.executable, "bundle": str(bundle)}
    result, completed = run_blender_ui(SCRIPT, settings, tmp_path, timeout=300)
    assert "error" not in result, result["error"]
    assert result["invoke"] == ["RUNNING_MODAL"] and result["busy_after_invoke"]
    assert result["actions_after_invoke"] == 0  # nothing is written until the answer is there
    assert result["polls"] >= 1  # Blender ran its timers while the job ran
    assert any(message.startswith("segment ") and message.endswith(" of 3") for message in result["progress"]), result
    assert result["actions"] == ["a person walks forward (+2)"] and result["fps"] == 20
    assert result["starts"] == [1, 41, 81] and result["range"] == [1.0, 130.0]
    assert result["invoke_cancel"] == ["RUNNING_MODAL"] and result["cancel"] == ["FINISHED"]
    assert result["message_at_cancel"] is not None and result["message_at_cancel"].endswith(" of 48"), result
    assert result["actions_after_cancel"] == result["actions"]  # the cancelled sequence changed nothing
    assert result["objects_after_cancel"] == result["objects_before_cancel"]
    assert "Traceback" not in completed.stderr and "Traceback" not in completed.stdout, completed.stderr[-3000:]
