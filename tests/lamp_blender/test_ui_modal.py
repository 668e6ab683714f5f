"""The UI path of the backend operators in a real Blender UI (Debian's Blender 3.4 under Xvfb):
invoking "Generate from Text" in the LaMP tab returns at once (RUNNING_MODAL), a timer-driven modal operator polls
the job while Blender keeps drawing, and the actions appear when the answer is there; Cancel (with
the backend frozen, so the request is surely in flight) drops the answer and changes nothing."""

from __future__ import annotations

import sys

import pytest

from tests.lamp_blender.blender_ui import REPO, UI_PREAMBLE, needs_blender_ui, run_blender_ui

pytest.importorskip("torch", reason="the backend needs torch")
pytestmark = needs_blender_ui

UI_SCRIPT = (
    UI_PREAMBLE
    + r"""
result.update({"polls": 0, "polls_cancel": 0, "drawn_busy": 0, "drawn": 0})
from lamp_blender import panel
draw_status = panel._draw_status

def counting_draw_status(layout, *args):  # the sidebar's progress line, drawn while the job runs
    result["drawn"] += 1
    if SESSION.busy:
        result["drawn_busy"] += 1
    draw_status(layout, *args)

panel._draw_status = counting_draw_status

def override():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    area.spaces.active.show_region_ui = True
    return dict(window=window, area=area, region=next(r for r in area.regions if r.type == "WINDOW"))

def show_tab():
    # Blender 3.4 cannot pick a sidebar tab from Python: Ctrl+Wheel over the tab strip, as a user
    window = bpy.context.window_manager.windows[0]
    window.event_simulate(type="ESC", value="PRESS", x=10, y=10)  # close the splash screen
    window.event_simulate(type="ESC", value="RELEASE", x=10, y=10)
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    area.spaces.active.show_region_ui = True
    region = next(r for r in area.regions if r.type == "UI")
    x, y = region.x + region.width - 8, region.y + region.height - 60
    window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    for _ in range(3):
        window.event_simulate(type="WHEELDOWNMOUSE", value="PRESS", x=x, y=y, ctrl=True)
    bpy.app.timers.register(start, first_interval=0.5)

def start():
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    scene = bpy.context.scene
    scene.lamp.prompt, scene.lamp.seconds, scene.lamp.samples = "a person walks", 2.0, 2
    with bpy.context.temp_override(**override()):
        result["invoke"] = sorted(bpy.ops.lamp.generate("INVOKE_DEFAULT"))
    result["busy_after_invoke"] = SESSION.busy
    result["actions_after_invoke"] = len(bpy.data.actions)
    bpy.app.timers.register(wait_generated, first_interval=0.1)

def wait_generated():
    if SESSION.busy:
        result["polls"] += 1
        return 0.1
    # the job is done; the modal operator applies its answer at its next timer tick
    if not bpy.data.actions and result.setdefault("ticks_after_job", 0) < 50:
        result["ticks_after_job"] += 1
        return 0.1
    result["actions"] = sorted(a.name for a in bpy.data.actions)
    result["fps"] = bpy.context.scene.render.fps
    result["objects"] = sorted(o.name for o in bpy.data.objects if o.type == "ARMATURE")
    pid = SESSION.process.pid
    os.kill(pid, signal.SIGSTOP)  # the next request stays in flight
    result["stopped_pid"] = pid
    bpy.context.scene.lamp.prompt = "a person jumps"
    with bpy.context.temp_override(**override()):
        result["invoke_cancel"] = sorted(bpy.ops.lamp.generate("INVOKE_DEFAULT"))
        result["cancel"] = sorted(bpy.ops.lamp.cancel())
    bpy.app.timers.register(wait_cancelled, first_interval=0.1)
    return None

def wait_cancelled():
    if SESSION.busy or result["polls_cancel"] < 3:  # a few modal timer ticks after the cancel
        result["polls_cancel"] += 1
        return 0.1
    os.kill(result["stopped_pid"], signal.SIGCONT)
    result["actions_after_cancel"] = sorted(a.name for a in bpy.data.actions)
    finish()
    return None

bpy.app.timers.register(show_tab, first_interval=1.0)
"""
)


def test_generate_in_the_ui_polls_a_job_and_cancel_drops_it(tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    settings = {"repo": str(REPO), "python": sys.executable, "bundle": str(bundle)}
    result, completed = run_blender_ui(UI_SCRIPT, settings, tmp_path, timeout=240, simulate_events=True)
    assert result["invoke"] == ["RUNNING_MODAL"] and result["busy_after_invoke"]
    assert result["actions_after_invoke"] == 0  # nothing is written until the answer is there
    assert result["polls"] >= 1  # Blender ran its timers (drew the UI) while the job ran
    assert result["drawn_busy"] >= 1, result  # and the LaMP tab showed the job's progress
    assert result["actions"] == ["a person walks #0", "a person walks #1"] and result["fps"] == 20, result
    assert result["objects"] == ["LaMP_SMPL"]
    assert result["invoke_cancel"] == ["RUNNING_MODAL"] and result["cancel"] == ["FINISHED"]
    assert result["actions_after_cancel"] == result["actions"]
    assert "Traceback" not in completed.stderr and "Traceback" not in completed.stdout, completed.stderr[-3000:]


BVH_UI_SCRIPT = (
    UI_PREAMBLE
    + r"""
result.update({"polls": 0, "progress": []})

def override():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    return dict(window=window, area=area, region=next(r for r in area.regions if r.type == "WINDOW"))

@guarded
def start():
    bpy.context.scene.lamp.library = "ui_takes"
    areas_before = sum(len(w.screen.areas) for w in bpy.context.window_manager.windows)
    with bpy.context.temp_override(**override()):
        result["invoke"] = sorted(bpy.ops.lamp.add_bvh_folder("INVOKE_DEFAULT"))
    bpy.app.timers.register(lambda: browser(areas_before), first_interval=0.5)

@guarded
def browser(areas_before):
    windows = bpy.context.window_manager.windows
    result["file_browser"] = any(a.type == "FILE_BROWSER" for w in windows for a in w.screen.areas)
    for window in list(windows)[1:]:  # close the browser: the chosen folder comes in the next call
        with bpy.context.temp_override(window=window):
            bpy.ops.wm.window_close()
    with bpy.context.temp_override(**override()):
        result["execute"] = sorted(bpy.ops.lamp.add_bvh_folder("EXEC_DEFAULT", directory=settings["folder"]))
    result["busy_after_execute"] = SESSION.busy
    bpy.app.timers.register(wait, first_interval=0.1)
    return None

@guarded
def wait():
    if SESSION.busy:
        result["polls"] += 1
        result["progress"].append(SESSION.job.status_line())
        return 0.1
    if result.setdefault("ticks_after_job", 0) < 5:  # the modal operator reports at its next timer tick
        result["ticks_after_job"] += 1
        return 0.1
    result["libraries"] = SESSION.process.client.libraries()
    result["hits"] = sorted(h["id"] for h in SESSION.process.client.search("ui_takes", text="a person walks")["hits"])
    finish()
    return None

bpy.app.timers.register(start, first_interval=1.0)
"""
)


def test_the_bvh_folder_operator_opens_a_folder_browser_and_indexes_without_blocking(tiny_backend_files, tmp_path):
    from backend.motion.bvh import write_bvh
    from backend.motion.synthetic import random_motion

    bundle, _ = tiny_backend_files
    folder = tmp_path / "mocap"
    folder.mkdir()
    for index in range(3):
        write_bvh(folder / f"take{index}.bvh", random_motion("t2m", 196, seed=index), position_channels="root")
    settings = {
        "repo": str(REPO),
        "python": sys.executable,
        "bundle": str(bundle),
        "folder": str(folder),
        "libraries": str(tmp_path / "libraries"),
    }
    result, completed = run_blender_ui(BVH_UI_SCRIPT, settings, tmp_path, timeout=240)
    assert "error" not in result, result.get("error")
    assert result["invoke"] == ["RUNNING_MODAL"] and result["file_browser"], result
    assert result["execute"] == ["RUNNING_MODAL"] and result["busy_after_execute"], result  # returns at once
    assert result["polls"] >= 1 and any("Indexing BVH folder" in line for line in result["progress"]), result
    assert "ui_takes" in result["libraries"] and result["hits"] == ["take0", "take1", "take2"], result
    assert "Traceback" not in completed.stderr and "Traceback" not in completed.stdout, completed.stderr[-3000:]
