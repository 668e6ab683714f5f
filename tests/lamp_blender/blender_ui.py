"""Running a test script in a real Blender UI: Debian's Blender 3.4 under Xvfb, for the tests of the
modal operators (timers, drawing, Esc), which the bpy module cannot run (it has no window manager)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# The start every UI script shares: the settings that run_blender_ui passes, the add-on registered and its
# backend configured, `result` (what the script reports), `finish()` (write it, stop the backend, quit)
# and `guarded` (a timer that raises ends Blender with the error instead of leaving it running).
UI_PREAMBLE = r"""
import json, os, signal, sys, time, traceback
import bpy
settings = json.loads(sys.argv[sys.argv.index("--") + 1])
sys.path.insert(0, settings["repo"])
import lamp_blender
from lamp_blender.backend_process import BackendConfig
from lamp_blender.session import SESSION
lamp_blender.register()
SESSION.configure(BackendConfig(python=settings["python"], bundle=settings["bundle"], checkout=settings["repo"],
                                library_root=settings.get("libraries", "")))
result = {}

def finish():
    with open(settings["out"], "w") as stream:
        json.dump(result, stream)
    SESSION.shutdown()
    bpy.ops.wm.quit_blender()

def guarded(function):
    def call(*args):
        try:
            return function(*args)
        except Exception:
            result["error"] = traceback.format_exc()
            finish()
            return None
    return call
"""

needs_blender_ui = pytest.mark.skipif(
    shutil.which("blender") is None or shutil.which("xvfb-run") is None,
    reason="needs Debian's blender and xvfb-run (apt-get install blender xvfb)",
)


def run_blender_ui(
    script: str, settings: dict, folder: Path, *, timeout: float, simulate_events: bool = False
) -> tuple[dict, subprocess.CompletedProcess]:
    """Run `script` in Blender with `settings` as the JSON argument after "--" (plus "out": the file the
    script writes its result to) -> (that result, the finished process). Fails when no result was written.
    `simulate_events` lets the script send key events (Blender's --enable-event-simulate)."""
    path, out = folder / "ui_script.py", folder / "result.json"
    path.write_text(script)
    command = ["xvfb-run", "-a", "-s", "-screen 0 1280x800x24", "blender", "--factory-startup"]
    if simulate_events:
        command.append("--enable-event-simulate")
    command += ["--python-exit-code", "1", "--python", str(path), "--", json.dumps({**settings, "out": str(out)})]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=timeout, cwd=folder)
    assert out.is_file(), completed.stdout[-3000:] + completed.stderr[-3000:]
    return json.loads(out.read_text()), completed
