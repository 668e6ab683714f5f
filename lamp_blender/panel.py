"""The 3D view's sidebar tab "LaMP": generate from text, edit the active action, search libraries."""

from __future__ import annotations

import bpy

from . import action_compat, motions, preferences, ui_text
from .jobs import JobState
from .session import SESSION

SCORE_UNITS = 2.0  # the score column of the results list: "0.45" and its padding, in ui units (20 px)


class LAMP_UL_hits(bpy.types.UIList):
    """Search results: caption (the id when it has none) and score; the active one's full caption
    and id are in the box under the list (a list row cannot have a tooltip of its own)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_property, index=0, flt_flag=0):
        row = layout.row(align=True)
        row.label(text=item.caption or item.motion_id, icon="ACTION")
        score = row.row(align=True)
        score.alignment = "RIGHT"
        score.ui_units_x = SCORE_UNITS
        score.label(text=f"{item.score:.2f}")


class _LampPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "LaMP"


class LAMP_PT_main(_LampPanel, bpy.types.Panel):
    bl_idname = "LAMP_PT_main"
    bl_label = "Text to Motion"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.lamp
        _draw_status(layout, context)
        layout.prop(settings, "prompt", text="")
        column = layout.column(align=True)
        column.prop(settings, "seconds")
        column.prop(settings, "samples")
        row = column.row()
        row.enabled = settings.samples > 1
        row.prop(settings, "rank_samples")
        column.prop(settings, "seed")
        layout.prop(settings, "foot_lock")
        layout.prop(settings, "use_bundle_defaults")
        _draw_guidance(layout, context, settings)
        layout.prop(settings, "target", text="Target")
        if settings.target is None and (context.active_object is None or context.active_object.type != "ARMATURE"):
            ui_text.label_wrapped(layout, context, "Makes a new SMPL rig", icon="INFO")
        layout.operator("lamp.generate", icon="PLAY")
        _draw_match_warning(layout, context)
        layout.label(text="Sets the scene to 20 fps", icon="TIME")


class LAMP_PT_edit(_LampPanel, bpy.types.Panel):
    bl_idname = "LAMP_PT_edit"
    bl_label = "Active Action"
    bl_parent_id = "LAMP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        settings = context.scene.lamp
        obj = context.active_object
        action = obj.animation_data.action if obj is not None and obj.animation_data is not None else None
        if action is not None and "lamp_caption" in action.keys():
            ui_text.label_wrapped(layout, context, f"Caption: {action['lamp_caption']}", icon="TEXT")
        layout.operator("lamp.caption", icon="TEXT")
        column = layout.column(align=True)
        column.prop(settings, "continue_seconds")
        column.operator("lamp.continue_action", text="Continue")
        column = layout.column(align=True)
        row = column.row(align=True)
        row.prop(settings, "inbetween_first", text="From")
        row.prop(settings, "inbetween_last", text="To")
        column.operator("lamp.inbetween")


class LAMP_PT_library(_LampPanel, bpy.types.Panel):
    bl_idname = "LAMP_PT_library"
    bl_label = "Motion Library"
    bl_parent_id = "LAMP_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.lamp
        column = layout.column(align=True)  # a row would cut a library's name ("scree...") for the count
        column.prop(settings, "library")
        column.prop(settings, "k")
        row = layout.row(align=True)
        row.prop(settings, "search_text", text="")
        row.operator("lamp.search", text="", icon="VIEWZOOM")
        layout.operator("lamp.find_similar", icon="ACTION")
        layout.template_list("LAMP_UL_hits", "", settings, "hits", settings, "hit_index", rows=4)
        _draw_active_hit(layout, context, settings)
        if settings.no_close_match and len(settings.hits):
            ui_text.label_wrapped(layout, context, "No close match in the library", icon="INFO")
        layout.operator("lamp.apply_hit", text="Apply as New Action", icon="IMPORT")
        layout.operator("lamp.add_to_library", icon="ADD")
        # "Add BVH Folder to Library" is wider than the default sidebar in 4.x / 5.0's font
        layout.operator("lamp.add_bvh_folder", text="Add BVH Folder", icon="FILE_FOLDER")


def _draw_match_warning(layout, context) -> None:
    """Under Generate: a warning when the active armature's action has a LaMP match below the
    threshold it was generated under (motions.low_match), wrapped to the sidebar's width."""
    obj = context.active_object
    if obj is None or obj.type != "ARMATURE":
        return
    low = motions.low_match(action_compat.active_action(obj))
    if low is None:
        return
    warning = motions.UNKNOWN_WARNING[:1].upper() + motions.UNKNOWN_WARNING[1:]
    ui_text.label_wrapped(layout, context, f"{warning} (match {low[0]:.2f}, below {low[1]:.2f})", icon="ERROR")


def _draw_status(layout, context=None) -> None:
    """The job in flight: a bar (its label and progress), Cancel beside it and what it waits for
    under it, wrapped; else the backend's last crash report, wrapped."""
    context = context if context is not None else bpy.context
    job = SESSION.job
    if job is not None and job.poll() is JobState.RUNNING:
        box = layout.box()
        row = box.row(align=True)
        percent = f"{job.progress:.0%}"
        bar = f"{job.label} {percent}"
        has_bar = hasattr(row, "progress")  # Blender 4.0+; before, a label with an icon
        # the bar's room: the box's text width less the Cancel button beside it (and the label's icon)
        if not ui_text.fits(bar, ui_text.label_units(context, icon=not has_bar, boxed=True) - ui_text.ICON_UNITS):
            bar = percent
        if has_bar:
            row.progress(factor=job.progress, type="BAR", text=bar)
        else:
            row.label(text=bar, icon="TIME")
        cancel = row.row(align=True)
        cancel.ui_units_x = 1  # an icon's width: the bar gets the rest
        cancel.operator("lamp.cancel", text="", icon="CANCEL")
        ui_text.label_wrapped(box, context, f"{job.message} ({job.elapsed:.0f}\u00a0s)", boxed=True)
        return
    process = SESSION.process
    if process is not None and process.last_report:
        ui_text.label_wrapped(layout, context, process.last_report, icon="ERROR")


def bundle_defaults(context) -> dict | None:
    """The guidance and iterations a request without them gets: the running backend's bundle's, while
    the preferences (or the configured session) would send the next request to that same backend."""
    process = SESSION.process
    if process is None or process.config != SESSION.config(preferences.get_preferences(context)):
        return None
    return process.generation_defaults()


def _draw_guidance(layout, context, settings) -> None:
    """Guidance and iterations: editable without "Bundle defaults"; with it, greyed and showing what
    the bundle uses (it is not what the fields hold), or saying they are not known yet."""
    column = layout.column(align=True)
    if not settings.use_bundle_defaults:
        column.prop(settings, "guidance")
        column.prop(settings, "iterations")
        return
    column.enabled = False
    defaults = bundle_defaults(context)
    values = (
        (("Guidance", f"{float(defaults['guidance']):.2f}"), ("Iterations", str(int(defaults["iterations"]))))
        if defaults is not None
        else (("Guidance", "bundle's"), ("Iterations", "bundle's"))
    )
    for name, value in values:
        row = column.box().row(align=True)
        row.label(text=name)
        right = row.row(align=True)
        right.alignment = "RIGHT"
        right.label(text=value)
    if defaults is None:
        ui_text.label_wrapped(column, context, "Known once backend runs")


def _draw_active_hit(layout, context, settings) -> None:
    """The selected search result in full: its caption wrapped, its id and score."""
    if not 0 <= settings.hit_index < len(settings.hits):
        return
    hit = settings.hits[settings.hit_index]
    box = layout.box()
    ui_text.label_wrapped(box, context, hit.caption or "(no caption)", icon="TEXT", boxed=True)
    ui_text.label_wrapped(box, context, f"{hit.motion_id}, score {hit.score:.2f}", icon="BLANK1", boxed=True)


CLASSES = (LAMP_UL_hits, LAMP_PT_main, LAMP_PT_edit, LAMP_PT_library)
