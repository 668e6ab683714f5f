"""The 3D view's sidebar tab "LaMP": generate from text, edit the active action, search libraries."""

from __future__ import annotations

import bpy

from .jobs import JobState
from .session import SESSION


class LAMP_UL_hits(bpy.types.UIList):
    """Search results: score, id and caption."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_property, index=0, flt_flag=0):
        row = layout.row(align=True)
        row.label(text=f"{item.score:.2f}")
        row.label(text=item.motion_id, icon="ACTION")
        row.label(text=item.caption)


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
        _draw_status(layout)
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
        sub = layout.column(align=True)
        sub.enabled = not settings.use_bundle_defaults
        sub.prop(settings, "guidance")
        sub.prop(settings, "iterations")
        layout.prop(settings, "target", text="Target")
        if settings.target is None and (context.active_object is None or context.active_object.type != "ARMATURE"):
            layout.label(text="A new SMPL-style armature will be made", icon="INFO")
        layout.operator("lamp.generate", icon="PLAY")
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
            layout.label(text=f"Caption: {action['lamp_caption']}", icon="TEXT")
        layout.operator("lamp.caption", icon="TEXT")
        row = layout.row(align=True)
        row.prop(settings, "continue_seconds")
        row.operator("lamp.continue_action", text="Continue")
        column = layout.column(align=True)
        row = column.row(align=True)
        row.prop(settings, "inbetween_first")
        row.prop(settings, "inbetween_last")
        column.operator("lamp.inbetween")


class LAMP_PT_library(_LampPanel, bpy.types.Panel):
    bl_idname = "LAMP_PT_library"
    bl_label = "Motion Library"
    bl_parent_id = "LAMP_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.lamp
        row = layout.row(align=True)
        row.prop(settings, "library")
        row.prop(settings, "k", text="")
        row = layout.row(align=True)
        row.prop(settings, "search_text", text="")
        row.operator("lamp.search", text="", icon="VIEWZOOM")
        layout.operator("lamp.find_similar", icon="ACTION")
        layout.template_list("LAMP_UL_hits", "", settings, "hits", settings, "hit_index", rows=4)
        layout.operator("lamp.apply_hit", text="Apply as New Action", icon="IMPORT")
        layout.operator("lamp.add_to_library", icon="ADD")
        layout.operator("lamp.add_bvh_folder", icon="FILE_FOLDER")


def _draw_status(layout) -> None:
    job = SESSION.job
    if job is not None and job.poll() is JobState.RUNNING:
        box = layout.box()
        row = box.row()
        if hasattr(row, "progress"):  # Blender 4.0+
            row.progress(factor=job.progress, type="BAR", text=job.status_line())
        else:
            row.label(text=f"{job.status_line()} {job.progress:.0%}", icon="TIME")
        row.operator("lamp.cancel", text="", icon="CANCEL")
        return
    process = SESSION.process
    if process is not None and process.last_report:
        layout.label(text=process.last_report, icon="ERROR")


CLASSES = (LAMP_UL_hits, LAMP_PT_main, LAMP_PT_edit, LAMP_PT_library)
