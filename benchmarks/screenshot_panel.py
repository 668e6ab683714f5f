"""Screenshots of the LaMP sidebar tab in a real Blender UI at the sidebar's default width.

    .venv/bin/python benchmarks/screenshot_panel.py --bundle models/default [--out docs] [--prompt TEXT]

Runs Debian's `blender` (apt-get install blender xvfb python3-numpy) under Xvfb with the add-on
loaded from this checkout (the legacy add-on path; Blender 3.4 has no extensions) and a real backend
on --bundle, then shows the panel in four states and shoots the 3D view each time:

  panel_<version>_idle.png      a new file before the first request (no armature, backend not started)
  panel_<version>_caption.png   a generated action, captioned by the bundle (Active Action open)
  panel_<version>_search.png    search results of a library made from the generated actions
  panel_<version>_progress.png  a generation in flight (the backend is paused with SIGSTOP meanwhile)
  panel_<version>.png           the four sidebars side by side, cropped from the shots above

Blender 3.4 cannot select a sidebar tab from Python (Region.active_panel_category arrived in 4.1), so
the script sends the events a user would: Ctrl+Wheel over the tab strip steps to the last tab, LaMP
(--enable-event-simulate); on 4.1+ it sets the category directly. The sidebar keeps Blender's default
width (the region's width is printed with each shot). The bpy module (Blender 5.0 as a Python module)
has no window to take a screenshot of: there tests/lamp_blender/test_panel_layout.py draws the panels
into a recording layout and checks every line against the width instead.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
INSIDE_FLAG = "--inside-blender"
STATES = ("idle", "caption", "search", "progress")
LONG_PROMPT = "a person walks forward, then waves with the right hand"
LIBRARY_PROMPTS = ("a person jumps up and down on the spot", "someone sits down slowly on a chair")


def outside(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs", help="folder for the PNG files (default docs/)")
    parser.add_argument("--bundle", type=Path, required=True, help="model bundle with t2m (and m2t for the caption)")
    parser.add_argument("--prompt", default=LONG_PROMPT)
    parser.add_argument("--size", default="1400x1200", help="screen size WIDTHxHEIGHT")
    args = parser.parse_args(argv)
    blender, xvfb = shutil.which("blender"), shutil.which("xvfb-run")
    if blender is None or xvfb is None:
        print(
            "error: needs Debian's blender and xvfb-run (apt-get install -y blender xvfb python3-numpy)",
            file=sys.stderr,
        )
        return 2
    if not (args.bundle / "manifest.json").is_file():
        print(f"error: --bundle {args.bundle}: no model bundle there (manifest.json missing)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lamp_shots_") as work:
        settings = {
            "work": work,
            "prompt": args.prompt,
            "bundle": str(args.bundle.absolute()),
            "python": sys.executable,
            "repo": str(REPO),
            "libraries": str(Path(work) / "libraries"),
        }
        width, height = args.size.split("x")
        command = [
            xvfb,
            "-a",
            "-s",
            f"-screen 0 {width}x{height}x24",
            blender,
            "--factory-startup",
            "--enable-event-simulate",
            "--window-geometry",
            "0",
            "0",
            width,
            height,
            "--python-exit-code",
            "1",
            "--python",
            str(Path(__file__).resolve()),
            "--",
            INSIDE_FLAG,
            json.dumps(settings),
        ]
        completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
        info_path = Path(work) / "shots.json"
        if completed.returncode != 0 or not info_path.is_file():
            print(completed.stdout[-3000:], completed.stderr[-3000:], sep="\n", file=sys.stderr)
            print("error: Blender did not write the screenshots", file=sys.stderr)
            return 1
        info = json.loads(info_path.read_text())
        version = info["version"]
        written = []
        for state in STATES:
            target = args.out / f"panel_{version}_{state}.png"
            shutil.copyfile(Path(work) / f"{state}.png", target)
            written.append(target)
        combined = args.out / f"panel_{version}.png"
        side_by_side([Path(work) / f"{state}.png" for state in STATES], info, combined)
        written.append(combined)
    print(
        f"Blender {version}: sidebar {info['sidebar_px']} px wide at UI scale {info['ui_scale']:.3f} "
        f"({info['sidebar_px'] / info['ui_scale']:.0f} units)"
    )
    for path in written:
        print(path)
    return 0


def side_by_side(shots: list[Path], info: dict, out: Path) -> None:
    """The sidebar of each area shot (its right `sidebar_px` columns), next to each other."""
    from PIL import Image

    crops = []
    for shot in shots:
        image = Image.open(shot).convert("RGB")
        crops.append(image.crop((image.width - info["sidebar_px"], 0, image.width, image.height)))
    gap = 12
    sheet = Image.new(
        "RGB", (sum(c.width for c in crops) + gap * (len(crops) - 1), max(c.height for c in crops)), (40, 40, 40)
    )
    x = 0
    for crop in crops:
        sheet.paste(crop, (x, 0))
        x += crop.width + gap
    temp = out.with_name(f".{out.stem}.{os.getpid()}.png")
    sheet.save(temp)
    os.replace(temp, out)


def inside(settings: dict) -> None:
    """Runs in Blender's UI: set the scene up, show the tab, take the shots from timers, quit."""
    import bpy

    sys.path.insert(0, settings["repo"])
    import lamp_blender
    from lamp_blender import panel
    from lamp_blender.backend_process import BackendConfig
    from lamp_blender.session import SESSION

    panel.LAMP_PT_edit.bl_options = set()  # open by default here: the caption is in it
    lamp_blender.register()
    SESSION.configure(
        BackendConfig(python=settings["python"], bundle=settings["bundle"], library_root=settings["libraries"])
    )
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    steps = iter(_steps(bpy, settings))

    def tick():
        try:
            return next(steps)
        except StopIteration:
            return None
        except Exception as error:  # noqa: BLE001 - leave Blender with a failing exit code and the reason
            import traceback

            traceback.print_exc()
            print(f"screenshot failed: {type(error).__name__}: {error}", flush=True)
            SESSION.shutdown()
            os._exit(1)

    bpy.app.timers.register(tick, first_interval=1.0)


def _view3d(bpy):
    window = bpy.context.window_manager.windows[0]
    area = max((a for a in window.screen.areas if a.type == "VIEW_3D"), key=lambda a: a.width * a.height)
    region = next(r for r in area.regions if r.type == "UI")
    return window, area, region


def _shoot(bpy, settings, name: str) -> None:
    window, area, _ = _view3d(bpy)
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.screen.screenshot_area(filepath=str(Path(settings["work"]) / f"{name}.png"))
    print(f"screenshot: {name}", flush=True)


def _redraw(bpy) -> None:
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            area.tag_redraw()


def _steps(bpy, settings):
    """Generator of timer steps (each yield: seconds until the next)."""
    import math
    import signal

    import mathutils

    from lamp_blender.session import SESSION

    window, area, region = _view3d(bpy)
    space = area.spaces.active
    space.show_region_ui = True
    window.event_simulate(type="ESC", value="PRESS", x=10, y=10)  # close the splash screen
    window.event_simulate(type="ESC", value="RELEASE", x=10, y=10)
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.lamp.create_armature()  # an active object: the tabs are Item, Tool, View, LaMP
    scene = bpy.context.scene
    yield 0.5
    window, area, region = _view3d(bpy)
    if hasattr(region, "active_panel_category"):  # Blender 4.1+
        region.active_panel_category = "LaMP"
    else:  # step through the tabs (Item, Tool, View, LaMP) as a user would, with Ctrl+Wheel
        # over the tab strip at the region's right edge (over a field, Ctrl+Wheel would change its value)
        x, y = region.x + region.width - 8, region.y + region.height - 60
        window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
        for _ in range(3):
            window.event_simulate(type="WHEELDOWNMOUSE", value="PRESS", x=x, y=y, ctrl=True)
    yield 0.5
    for obj in list(bpy.data.objects):  # a new file's state; the tab stays LaMP
        bpy.data.objects.remove(obj)
    scene.lamp.prompt = settings["prompt"]
    _redraw(bpy)
    yield 1.5
    _shoot(bpy, settings, "idle")
    window, area, region = _view3d(bpy)
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.lamp.create_armature()
    yield 0.5

    # the library the search shows: two other motions, captioned by their prompts
    window, area, region = _view3d(bpy)
    override = dict(window=window, area=area, region=region)
    scene.lamp.seconds, scene.lamp.samples = 3.0, 1
    for prompt in LIBRARY_PROMPTS:
        scene.lamp.prompt = prompt
        with bpy.context.temp_override(**override):
            bpy.ops.lamp.generate()  # blocking here; the UI path is the same job behind a modal timer
    scene.lamp.prompt, scene.lamp.seconds, scene.lamp.samples = settings["prompt"], 4.0, 2
    with bpy.context.temp_override(**override):
        bpy.ops.lamp.generate()
        bpy.ops.lamp.caption()
    scene.lamp.library = "screenshots"
    with bpy.context.temp_override(**override):
        bpy.ops.lamp.add_to_library()
    _frame_the_figure(bpy, math, mathutils)
    _redraw(bpy)
    yield 1.5
    _shoot(bpy, settings, "caption")

    scene.lamp.search_text = "a person waves"
    scene.lamp.k = 4
    with bpy.context.temp_override(**override):
        bpy.ops.lamp.search()
    caption = bpy.context.active_object.animation_data.action.get("lamp_caption", "")
    hits = [hit.caption for hit in scene.lamp.hits]
    scene.lamp.hit_index = hits.index(caption) if caption in hits else 0
    _redraw(bpy)
    yield 1.5
    _shoot(bpy, settings, "search")

    # a generation in flight: the backend is paused so the shot surely shows it running
    pid = SESSION.process.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        scene.lamp.prompt = "a person does a slow cartwheel to the left and lands on both feet"
        window, area, region = _view3d(bpy)
        with bpy.context.temp_override(window=window, area=area, region=region):
            bpy.ops.lamp.generate("INVOKE_DEFAULT")
        yield 2.5
        _redraw(bpy)
        yield 1.0
        _shoot(bpy, settings, "progress")
        SESSION.job.cancel()
    finally:
        os.kill(pid, signal.SIGCONT)
    yield 0.5
    window, area, region = _view3d(bpy)
    system = bpy.context.preferences.system
    info = {
        "version": ".".join(str(v) for v in bpy.app.version[:2]),
        "sidebar_px": region.width,
        "ui_scale": system.ui_scale * getattr(system, "pixel_size", 1.0),
        "hits": hits,
    }
    (Path(settings["work"]) / "shots.json").write_text(json.dumps(info))
    print(f"shots: {info}", flush=True)
    SESSION.shutdown()
    bpy.ops.wm.quit_blender()


def _frame_the_figure(bpy, math, mathutils) -> None:
    """Mid-motion, three-quarter view from the front left: the figure in a pose, in view."""
    scene = bpy.context.scene
    scene.frame_set((scene.frame_start + scene.frame_end) // 2)
    _, area, _ = _view3d(bpy)
    view = area.spaces.active.region_3d
    view.view_perspective = "PERSP"
    view.view_rotation = mathutils.Euler((math.radians(75), 0.0, math.radians(-35))).to_quaternion()
    armature = bpy.context.active_object
    pelvis = armature.matrix_world @ armature.pose.bones["Pelvis"].head
    view.view_location = (pelvis.x, pelvis.y, 0.85)
    view.view_distance = 3.6


if __name__ == "__main__":
    if INSIDE_FLAG in sys.argv:
        inside(json.loads(sys.argv[sys.argv.index(INSIDE_FLAG) + 1]))
    else:
        sys.exit(outside(sys.argv[1:]))
