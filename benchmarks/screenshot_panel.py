"""A screenshot of the LaMP sidebar tab in a real Blender UI, for the README.

    .venv/bin/python benchmarks/screenshot_panel.py [--out docs/panel.png] [--bundle DIR] [--prompt TEXT]

Runs Debian's `blender` (apt-get install blender xvfb) under Xvfb with the add-on loaded from this
checkout (the legacy add-on path; Blender 3.4 has no extensions), makes an SMPL-style armature, types
the prompt, and with --bundle generates a motion through the panel's operator against a real backend
before the shot. Blender 3.4 cannot select a sidebar tab from Python (Region.active_panel_category
arrived in 4.1), so the script sends the events a user would: Ctrl+Wheel over the tab strip steps to
the last tab, LaMP (--enable-event-simulate); on 4.1+ it sets the category directly. The sidebar keeps
its default width (simulated drags of its edge did not resize it), so long prompts show shortened.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
INSIDE_FLAG = "--inside-blender"


def outside(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "panel.png")
    parser.add_argument("--bundle", type=Path, help="model bundle: generate a motion before the shot")
    parser.add_argument("--prompt", default="a person walks and waves")
    parser.add_argument("--size", default="1500x900", help="screen size WIDTHxHEIGHT")
    args = parser.parse_args(argv)
    blender, xvfb = shutil.which("blender"), shutil.which("xvfb-run")
    if blender is None or xvfb is None:
        print("error: needs Debian's blender and xvfb-run (apt-get install -y blender xvfb)", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    temp = args.out.with_name(f".{args.out.stem}.{os.getpid()}.png")
    settings = {"out": str(temp), "prompt": args.prompt, "bundle": str(args.bundle.absolute()) if args.bundle else "",
                "python": sys.executable, "repo": str(REPO)}
    width, height = args.size.split("x")
    command = [xvfb, "-a", "-s", f"-screen 0 {width}x{height}x24", blender, "--factory-startup",
               "--enable-event-simulate", "--window-geometry", "0", "0", width, height,
               "--python-exit-code", "1", "--python", str(Path(__file__).resolve()), "--", INSIDE_FLAG,
               json.dumps(settings)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    if completed.returncode != 0 or not temp.is_file():
        print(completed.stdout[-3000:], completed.stderr[-3000:], sep="\n", file=sys.stderr)
        print("error: Blender did not write the screenshot", file=sys.stderr)
        return 1
    os.replace(temp, args.out)
    print(args.out)
    return 0


def inside(settings: dict) -> None:
    """Runs in Blender's UI: set the scene up, show the tab, take the shot from a timer, quit."""
    import bpy

    sys.path.insert(0, settings["repo"])
    import lamp_blender
    from lamp_blender.backend_process import BackendConfig
    from lamp_blender.session import SESSION

    lamp_blender.register()
    if settings["bundle"]:
        SESSION.configure(BackendConfig(python=settings["python"], bundle=settings["bundle"]))
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    steps = iter(_steps(bpy, settings))

    def tick():
        try:
            return next(steps)
        except StopIteration:
            return None
        except Exception as error:  # noqa: BLE001 - leave Blender with a failing exit code and the reason
            print(f"screenshot failed: {type(error).__name__}: {error}", flush=True)
            os._exit(1)

    bpy.app.timers.register(tick, first_interval=1.0)


def _view3d(bpy):
    window = bpy.context.window_manager.windows[0]
    area = max((a for a in window.screen.areas if a.type == "VIEW_3D"), key=lambda a: a.width * a.height)
    region = next(r for r in area.regions if r.type == "UI")
    return window, area, region


def _steps(bpy, settings):
    """Generator of timer steps (each yield: seconds until the next)."""
    import math

    import mathutils

    window, area, region = _view3d(bpy)
    space = area.spaces.active
    space.show_region_ui = True
    window.event_simulate(type="ESC", value="PRESS", x=10, y=10)  # close the splash screen
    window.event_simulate(type="ESC", value="RELEASE", x=10, y=10)
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.lamp.create_armature()
    scene = bpy.context.scene
    scene.lamp.prompt = settings["prompt"]
    scene.lamp.seconds, scene.lamp.samples = 4.0, 2
    yield 0.5
    window, area, region = _view3d(bpy)
    main_region = next(r for r in area.regions if r.type == "WINDOW")
    with bpy.context.temp_override(window=window, area=area, region=main_region):
        bpy.ops.view3d.view_selected()
    view = space.region_3d  # three-quarter view from the front left, slightly above
    view.view_perspective = "PERSP"
    view.view_rotation = mathutils.Euler((math.radians(75), 0.0, math.radians(-35))).to_quaternion()
    view.view_location = (0.0, 0.0, 0.9)
    view.view_distance = 3.4
    if hasattr(region, "active_panel_category"):  # Blender 4.1+
        region.active_panel_category = "LaMP"
    else:  # step through the tabs (Item, Tool, View, LaMP) as a user would, with Ctrl+Wheel
        # over the tab strip at the region's right edge (over a field, Ctrl+Wheel would change its value)
        x, y = region.x + region.width - 8, region.y + region.height - 60
        window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
        for _ in range(3):
            window.event_simulate(type="WHEELDOWNMOUSE", value="PRESS", x=x, y=y, ctrl=True)
    yield 0.5
    if settings["bundle"]:
        window, area, region = _view3d(bpy)
        with bpy.context.temp_override(window=window, area=area, region=region):
            bpy.ops.lamp.generate()  # blocking here; the UI path is the same job behind a modal timer
        scene.frame_set((scene.frame_start + scene.frame_end) // 2)  # mid-motion: the figure in a pose
        armature = bpy.context.active_object
        pelvis = armature.matrix_world @ armature.pose.bones["Pelvis"].head
        view.view_location = (pelvis.x, pelvis.y, 0.85)  # the figure has walked: keep it in view
    for area_ in window.screen.areas:
        area_.tag_redraw()
    yield 1.0
    window, area, region = _view3d(bpy)
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.screen.screenshot_area(filepath=settings["out"])
    print(f"screenshot: {settings['out']}", flush=True)
    _stop_backend()
    bpy.ops.wm.quit_blender()


def _stop_backend() -> None:
    from lamp_blender.session import SESSION

    SESSION.shutdown()


if __name__ == "__main__":
    if INSIDE_FLAG in sys.argv:
        inside(json.loads(sys.argv[sys.argv.index(INSIDE_FLAG) + 1]))
    else:
        sys.exit(outside(sys.argv[1:]))
