"""The LaMP sidebar at Blender's default width, in the bpy module (5.0.1; 4.2 too): the bpy module has
no window to take a screenshot of, so each panel is drawn into a recording layout that knows the
width every item gets (a row shares its width, a box takes its margins) and every label, button and
field is checked to fit with the text the panel gives it: long captions, progress lines and reports
wrap instead of being cut. Debian's Blender 3.4 shows the same panels in real screenshots
(benchmarks/screenshot_panel.py). Also: with "Bundle defaults" the greyed guidance and iterations
are the bundle's (from the backend's /v1/health), not the fields' own values."""

from __future__ import annotations

import re
import threading
from types import SimpleNamespace

import pytest

pytest.importorskip("bpy", reason="the bpy module (Blender as a Python module) is not installed")

from lamp_blender import ui_text  # noqa: E402

# The room of a panel's content in the default sidebar: the region, less the tab strip and margins
PANEL_UNITS = ui_text.DEFAULT_SIDEBAR_UNITS - 20 - 16 - 16  # less the tabs, the margins, the inner space
LABEL_PADDING = 12
ICON = 20
BOX = ui_text.BOX_UNITS
NUMBER_CHROME = 30  # a number field's arrows and inner padding
LONG_CAPTION = "a person walks forward slowly, stops, then waves with the right hand and looks straight ahead."


class Recorder:
    """A UILayout stand-in: records what a draw() adds, as a tree that can be given widths."""

    def __init__(self, kind="column", factor=0.0):
        self.kind, self.factor, self.items = kind, factor, []
        self.enabled, self.alignment, self.ui_units_x, self.active = True, "EXPAND", 0.0, True

    def _sub(self, kind, factor=0.0):
        child = Recorder(kind, factor)
        self.items.append(child)
        return child

    def column(self, align=False, heading=""):
        return self._sub("column")

    def row(self, align=False, heading=""):
        return self._sub("row")

    def box(self):
        return self._sub("box")

    def split(self, factor=0.0, align=False):
        return self._sub("split", factor)

    def label(self, text="", icon="NONE", **_):
        self.items.append(("label", text, icon, None))

    def operator(self, idname, text=None, icon="NONE", **_):
        self.items.append(("operator", text, icon, idname))
        return SimpleNamespace()

    def prop(self, data, name, text=None, icon="NONE", **_):
        self.items.append(("prop", text, icon, (data, name)))

    def progress(self, factor=0.0, type="BAR", text=""):
        self.items.append(("progress", text, "NONE", None))

    def template_list(self, *args, **kwargs):
        self.items.append(("list", "", "NONE", None))

    def separator(self, **_):
        pass

    # -- widths -----------------------------------------------------------------------------------
    def placed(self, width: float):
        """[(item, width it gets)] of every leaf, depth first."""
        if self.kind == "box":
            width -= BOX
        out = []
        shares = self._shares(width)
        for item, share in zip(self.items, shares):
            if isinstance(item, Recorder):
                out += item.placed(share)
            else:
                out.append((item, share))
        return out

    def _shares(self, width: float) -> list[float]:
        if self.kind == "split" and self.items:
            first = width * (self.factor or 0.5)
            rest = (width - first) / max(len(self.items) - 1, 1)
            return [first] + [rest] * (len(self.items) - 1)
        if self.kind != "row":
            return [width] * len(self.items)
        fixed = [item.ui_units_x * 20 if isinstance(item, Recorder) and item.ui_units_x else 0.0 for item in self.items]
        free = [i for i, f in enumerate(fixed) if not f]
        share = (width - sum(fixed)) / max(len(free), 1)
        return [f if f else share for f in fixed]

    def texts(self) -> list[str]:
        return [item[1] for item, _ in self.placed(PANEL_UNITS) if item[1]]


def _operator_label(bpy, idname: str) -> str:
    module, name = idname.split(".")
    return getattr(getattr(bpy.ops, module), name).get_rna_type().name


def _needed(bpy, item) -> float | None:
    """The width `item` needs to show its text uncut (None: nothing to check)."""
    kind, text, icon, target = item
    icon_units = ICON if icon not in ("NONE", None) else 0
    if kind == "label":
        return ui_text.text_width(text) + LABEL_PADDING + icon_units if text else None
    if kind == "progress":
        return ui_text.text_width(text) + LABEL_PADDING
    if kind == "operator":
        label = _operator_label(bpy, target) if text is None else text
        return ui_text.text_width(label) + LABEL_PADDING + icon_units if label else ICON
    if kind == "prop":
        data, name = target
        prop = data.bl_rna.properties[name]
        label = prop.name if text is None else text
        if prop.type == "BOOLEAN":
            return ICON + ui_text.text_width(label) + LABEL_PADDING
        if prop.type in ("INT", "FLOAT"):
            value = getattr(data, name)
            shown = f"{value:.{prop.precision}f}" if prop.type == "FLOAT" else str(value)
            return ui_text.text_width(f"{label}{shown}" if label else shown) + NUMBER_CHROME
        if prop.type == "POINTER":
            return ui_text.text_width(label) + 60 if label else None
        return ui_text.text_width(label) + 40 if label else None
    return None


def _assert_fits(bpy, layout: Recorder, where: str) -> None:
    problems = []
    for item, width in layout.placed(PANEL_UNITS):
        needed = _needed(bpy, item)
        if needed is not None and needed > width:
            problems.append(f"{item[0]} {item[1] or item[3]!r} needs {needed:.0f} of {width:.0f} units")
    assert not problems, f"{where}: " + "; ".join(problems)


def _draw(bpy, panel_class) -> Recorder:
    layout = Recorder()
    panel_class.draw(SimpleNamespace(layout=layout), bpy.context)
    return layout


def _all_panels(bpy):
    from lamp_blender import panel

    return [cls for cls in panel.CLASSES if issubclass(cls, bpy.types.Panel)]


def _armature_with_caption(bpy, caption: str):
    from lamp_blender import action_compat

    bpy.ops.lamp.create_armature()
    obj = bpy.context.active_object
    action = action_compat.new_action("a person walks forward #0", obj.name)
    action["lamp_caption"] = caption
    action_compat.assign(obj, action)
    return obj


class _KnownDefaults:
    """A session whose backend process reports the bundle's defaults (as a loaded server would)."""

    def __init__(self, defaults):
        from lamp_blender.backend_process import BackendConfig, BackendProcess

        class Process(BackendProcess):
            def generation_defaults(self):
                return defaults

        self.process = Process(BackendConfig(python=""))

    def __enter__(self):
        from lamp_blender.session import SESSION

        SESSION.adopt(self.process)
        return self.process

    def __exit__(self, *exc):
        from lamp_blender.session import SESSION

        SESSION.detach()


def test_every_panel_fits_the_default_sidebar_in_a_new_file(bpy):
    for panel_class in _all_panels(bpy):
        _assert_fits(bpy, _draw(bpy, panel_class), panel_class.__name__)
    texts = _draw(bpy, _all_panels(bpy)[0]).texts()
    assert "Makes a new SMPL rig" in texts  # the note, short enough not to be cut


def test_a_long_caption_is_wrapped_not_cut(bpy):
    from lamp_blender import panel

    _armature_with_caption(bpy, LONG_CAPTION)
    layout = _draw(bpy, panel.LAMP_PT_edit)
    _assert_fits(bpy, layout, "Active Action")
    lines = [text for text in layout.texts() if text in LONG_CAPTION or text.startswith("Caption:")]
    assert len(lines) >= 3 and " ".join(lines) == f"Caption: {LONG_CAPTION}"
    assert {"From", "To"} <= {item[1] for item, _ in layout.placed(PANEL_UNITS) if item[0] == "prop"}


def test_search_results_show_the_active_hits_caption_in_full(bpy):
    from lamp_blender import panel

    settings = bpy.context.scene.lamp
    settings.hits.clear()
    for index, caption in enumerate([LONG_CAPTION, "someone sits down", ""]):
        hit = settings.hits.add()
        hit.motion_id, hit.score, hit.caption, hit.library = f"a_long_motion_identifier_{index:03d}", 0.45, caption, "x"
    settings.hit_index = 0
    layout = _draw(bpy, panel.LAMP_PT_library)
    _assert_fits(bpy, layout, "Motion Library")
    texts = layout.texts()
    assert " ".join(t for t in texts if t in LONG_CAPTION) == LONG_CAPTION
    assert any("a_long_motion_identifier_000" in t or t.startswith("a_long_motion") for t in texts)
    settings.hit_index = 2
    assert "(no caption)" in _draw(bpy, panel.LAMP_PT_library).texts()

    # a row of the list: the caption (the id without one) and the score in a column that fits it
    for hit in settings.hits:
        row = Recorder()
        panel.LAMP_UL_hits.draw_item(None, bpy.context, row, settings, hit, 0, settings, "hit_index")
        placed = row.placed(PANEL_UNITS - 2 * ICON)  # the list's own margins and its scroll bar
        assert placed[0][0][1] == (hit.caption or hit.motion_id)
        score, width = placed[-1]
        assert score[1] == "0.45" and _needed(bpy, score) <= width
    settings.hits.clear()


def test_a_running_job_and_a_crash_report_wrap_to_the_sidebar(bpy):
    from lamp_blender import panel
    from lamp_blender.backend_process import BackendConfig, BackendProcess
    from lamp_blender.jobs import Job
    from lamp_blender.session import SESSION

    release = threading.Event()
    job = Job(
        lambda job: (job.set_progress(0.45, "captioning 120 of 240 takes of the folder"), release.wait(30)),
        "Indexing BVH folder",
    ).start()
    SESSION.job = job
    try:
        layout = _draw(bpy, panel.LAMP_PT_main)
        _assert_fits(bpy, layout, "Text to Motion, a job running")
        texts = layout.texts()
        assert any(t.endswith("45%") for t in texts), texts  # the bar: its label and progress (or the progress)
        message = " ".join(t for t in texts if t.startswith(("captioning", "takes", "of the", "folder", "the")))
        assert re.fullmatch(r"captioning 120 of 240 takes of the folder \(\d+\u00a0s\)", message), texts
    finally:
        release.set()
        job.wait(10)
        SESSION.job = None
    process = BackendProcess(BackendConfig(python=""))
    process.last_report = "the backend stopped (exit code -9: Killed by the kernel's out-of-memory killer) again"
    SESSION.adopt(process)
    try:
        layout = _draw(bpy, panel.LAMP_PT_main)
        _assert_fits(bpy, layout, "Text to Motion, a report")
        assert " ".join(t for t in layout.texts() if t in process.last_report) == process.last_report
    finally:
        SESSION.detach()


def test_bundle_defaults_show_what_the_bundle_uses_greyed(bpy):
    from lamp_blender import panel

    settings = bpy.context.scene.lamp
    settings.use_bundle_defaults, settings.guidance, settings.iterations = True, 4.0, 10
    layout = _draw(bpy, panel.LAMP_PT_main)
    texts = layout.texts()
    assert "4.00" not in texts and texts[texts.index("Guidance") + 1] == "bundle's"  # unknown until it runs
    assert "Known once backend runs" in texts
    with _KnownDefaults({"guidance": 0.0, "iterations": 12, "max_frames": 196}):
        layout = _draw(bpy, panel.LAMP_PT_main)
        _assert_fits(bpy, layout, "Text to Motion, bundle defaults")
        texts = layout.texts()
        assert texts[texts.index("Guidance") + 1] == "0.00" and texts[texts.index("Iterations") + 1] == "12"
        props = [item[3][1] for item, _ in layout.placed(PANEL_UNITS) if item[0] == "prop"]
        assert "guidance" not in props and "iterations" not in props  # not the fields' own 4.00 and 10
        settings.use_bundle_defaults = False
        layout = _draw(bpy, panel.LAMP_PT_main)
        props = [item[3][1] for item, _ in layout.placed(PANEL_UNITS) if item[0] == "prop"]
        assert "guidance" in props and "iterations" in props and "0.00" not in layout.texts()
        _assert_fits(bpy, layout, "Text to Motion, own guidance")
    settings.use_bundle_defaults = True


def test_the_greyed_defaults_are_the_ones_a_generation_records(bpy, backend_session):
    """Against a real backend: what the panel shows is what /v1/health reports and what the
    generated action records as used."""
    from lamp_blender import panel

    defaults = backend_session.generation_defaults()
    health = backend_session.client.health()["bundle"]["generation"]
    assert defaults == health and set(defaults) >= {"guidance", "iterations"}
    settings = bpy.context.scene.lamp
    settings.use_bundle_defaults, settings.guidance, settings.iterations = True, 7.5, 3
    texts = _draw(bpy, panel.LAMP_PT_main).texts()
    shown = float(texts[texts.index("Guidance") + 1]), int(texts[texts.index("Iterations") + 1])
    settings.prompt, settings.seconds, settings.samples = "a person walks", 1.0, 1
    assert bpy.ops.lamp.generate() == {"FINISHED"}
    action = bpy.context.active_object.animation_data.action
    assert (round(float(action["lamp_guidance"]), 2), int(action["lamp_iterations"])) == shown
    assert shown == (round(float(defaults["guidance"]), 2), int(defaults["iterations"]))
