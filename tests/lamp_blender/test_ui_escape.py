"""Esc in a real Blender UI (Debian's Blender 3.4 under Xvfb): it cancels the backend's start, a
generation in flight with the mouse over the sidebar or over the viewport (the backend frozen with
SIGSTOP, so the request is surely in flight), and a warm generation whose Esc is queued before the
modal timer's first tick, however fast the backend answers. Nothing is written in any of these; a
generation without Esc still lands (the control)."""

from __future__ import annotations

import sys

import pytest

from tests.lamp_blender.blender_ui import REPO, UI_PREAMBLE, needs_blender_ui, run_blender_ui

pytest.importorskip("torch", reason="the backend needs torch")
pytestmark = needs_blender_ui

ESC_SCRIPT = (
    UI_PREAMBLE
    + r"""
from lamp_blender.jobs import JobState

def view3d():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    area.spaces.active.show_region_ui = True
    return window, area, {r.type: r for r in area.regions}

def invoke(operator):
    window, area, regions = view3d()
    with bpy.context.temp_override(window=window, area=area, region=regions["WINDOW"]):
        return sorted(operator("INVOKE_DEFAULT"))

def press_esc(over):
    window, area, regions = view3d()
    region = regions[over]
    x, y = region.x + region.width // 2, region.y + region.height // 2
    window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    window.event_simulate(type="ESC", value="PRESS", x=x, y=y)
    window.event_simulate(type="ESC", value="RELEASE", x=x, y=y)
    return time.monotonic()

def later(function, seconds):
    bpy.app.timers.register(guarded(function), first_interval=seconds)

def wait_for(condition, then, limit=120.0):
    started = time.monotonic()
    def check():
        if condition():
            then(time.monotonic() - started)
            return None
        if time.monotonic() - started > limit:
            result["error"] = f"timed out waiting for {then.__name__}"
            finish()
            return None
        return 0.01
    bpy.app.timers.register(guarded(check), first_interval=0.01)

@guarded
def start():
    window, _, _ = view3d()
    window.event_simulate(type="ESC", value="PRESS", x=10, y=10)  # the splash screen
    window.event_simulate(type="ESC", value="RELEASE", x=10, y=10)
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    later(start_backend, 0.5)  # after that Esc has been handled: it would cancel the start

def start_backend():
    result["start_invoke"] = invoke(bpy.ops.lamp.backend_start)
    later(esc_the_start, 0.3)

def esc_the_start():
    result["start_busy_before_esc"] = SESSION.busy
    job = SESSION.job
    pressed = press_esc("WINDOW")
    def done(waited):
        result["start_state"] = job.poll().value
        result["start_esc_s"] = round(time.monotonic() - pressed, 3)
        later(restart, 1.0)  # the cancelled start's server is stopped on a thread meanwhile
    def restart():
        result["running_after_start_esc"] = SESSION.process.running
        result["start_invoke_again"] = invoke(bpy.ops.lamp.backend_start)
        wait_for(lambda: not SESSION.busy, started)
    wait_for(lambda: job.poll() is not JobState.RUNNING, done)

def started(waited):
    result["running"] = SESSION.process.running
    bpy.ops.lamp.create_armature()
    bpy.context.scene.lamp.prompt, bpy.context.scene.lamp.seconds = "a person walks", 2.0
    result["pid"] = SESSION.process.pid
    os.kill(result["pid"], signal.SIGSTOP)
    frozen("UI")

def frozen(over):
    result[f"invoke_{over}"] = invoke(bpy.ops.lamp.generate)
    def esc():
        job = SESSION.job
        result[f"busy_before_esc_{over}"] = SESSION.busy
        pressed = press_esc(over)
        def cancelled(waited):
            result[f"state_{over}"] = job.poll().value
            result[f"esc_s_{over}"] = round(time.monotonic() - pressed, 3)
            result[f"actions_{over}"] = len(bpy.data.actions)
            if over == "UI":
                later(lambda: frozen("WINDOW"), 0.3)
            else:
                os.kill(result["pid"], signal.SIGCONT)
                later(warm, 0.5)
        wait_for(lambda: job.poll() is not JobState.RUNNING and not SESSION.busy, cancelled)
    later(esc, 0.5)

def warm():
    result["warm_invoke"] = invoke(bpy.ops.lamp.generate)
    job = SESSION.job
    press_esc("WINDOW")  # queued before the modal timer's first tick
    def settled(waited):
        result["warm_actions"] = len(bpy.data.actions)
        result["warm_job"] = job.poll().value
        later(control, 0.3)
    wait_for(lambda: not SESSION.busy and job.poll() is not JobState.RUNNING, lambda w: later(lambda: settled(w), 0.5))

def control():
    result["control_invoke"] = invoke(bpy.ops.lamp.generate)
    def landed(waited):
        result["control_actions"] = sorted(a.name for a in bpy.data.actions)
        finish()
    wait_for(lambda: len(bpy.data.actions) > 0, landed)

bpy.app.timers.register(start, first_interval=1.0)
"""
)


def test_esc_cancels_the_start_and_any_generation_while_its_job_runs(tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    settings = {"repo": str(REPO), "python": sys.executable, "bundle": str(bundle)}
    result, completed = run_blender_ui(ESC_SCRIPT, settings, tmp_path, timeout=300, simulate_events=True)
    assert "error" not in result, result["error"]
    # the start: Esc in the window it was invoked from cancels it, and no server is left running
    assert result["start_invoke"] == ["RUNNING_MODAL"] and result["start_busy_before_esc"], result
    assert result["start_state"] == "cancelled" and not result["running_after_start_esc"], result
    assert result["running"], result
    # a generation in flight, Esc with the mouse over the sidebar, then over the viewport
    for over in ("UI", "WINDOW"):
        assert result[f"invoke_{over}"] == ["RUNNING_MODAL"] and result[f"busy_before_esc_{over}"], result
        assert result[f"state_{over}"] == "cancelled" and result[f"actions_{over}"] == 0, result
    # a warm generation: Esc right after the click drops it even if the backend has already answered
    assert result["warm_invoke"] == ["RUNNING_MODAL"] and result["warm_actions"] == 0, result
    assert result["control_actions"] == ["a person walks"], result
    print({k: v for k, v in result.items() if k.startswith(("esc_s", "start_esc_s"))})
    assert "Traceback" not in completed.stderr and "Traceback" not in completed.stdout, completed.stderr[-3000:]
