"""The Sequence sub-panel of the LaMP sidebar: several prompts made into one continuous action.

The segments come from the timeline markers whose names are prompts (each marker starts its
segment, the last runs to the scene's end frame; the action starts at the first marker), or, when
no marker names a prompt, from the panel's list of prompts and seconds (the action starts at the
scene's start frame). "Generate Sequence" sends them to the backend's sequence job, shows its
progress segment by segment, and makes ONE action on the target armature (the Text to Motion
panel's Target, Seed, Foot Lock and guidance settings), each segment's prompt, start frame and
seconds stored on it. Like every backend operator it runs as a Job: non-blocking in the UI (Esc or
the panel's Cancel button cancels, and the backend stops making it), blocking under -b and from
scripts; cancelled or failed, it leaves the file as it was.
"""

from __future__ import annotations

import bpy

from . import limits, motions, rig, sequence_motion, skeleton_data
from .backend_operators import Prepared, _BackendOperator, _generation_options, _settings
from .client import BackendError

# the progress bar's share for the segments: the job itself reports 0.1 .. 0.3 before, 0.9 after
PROGRESS_START, PROGRESS_WIDTH = 0.3, 0.6


class LampSequenceItem(bpy.types.PropertyGroup):
    prompt: bpy.props.StringProperty(name="Prompt", description="What this segment of the motion should show")
    seconds: bpy.props.FloatProperty(
        name="Seconds",
        description="How long this segment lasts (at least 0.4 s)",
        default=3.0,
        min=limits.MIN_SEGMENT_SECONDS,
        max=limits.MAX_TOTAL_SECONDS,
        soft_max=limits.SOFT_MAX_SEGMENT_SECONDS,
    )


class LampSequenceSettings(bpy.types.PropertyGroup):
    items: bpy.props.CollectionProperty(type=LampSequenceItem)
    index: bpy.props.IntProperty(default=0)


def _sequence(context):
    return context.scene.lamp_sequence


class LAMP_UL_sequence(bpy.types.UIList):
    """The panel's segments: prompt and seconds."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_property, index=0, flt_flag=0):
        row = layout.row(align=True)
        row.prop(item, "prompt", text="", emboss=False, icon="ACTION")
        row.prop(item, "seconds", text="")


class LAMP_OT_sequence_add(bpy.types.Operator):
    """Add a segment to the sequence list (the prompt of the Text to Motion panel, when one is set)"""

    bl_idname = "lamp.sequence_add"
    bl_label = "Add Segment"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        sequence = _sequence(context)
        if len(sequence.items) >= limits.MAX_SEGMENTS:
            self.report({"ERROR"}, f"a sequence has at most {limits.MAX_SEGMENTS} segments")
            return {"CANCELLED"}
        item = sequence.items.add()
        item.prompt = _settings(context).prompt.strip()
        sequence.index = len(sequence.items) - 1
        return {"FINISHED"}


class LAMP_OT_sequence_remove(bpy.types.Operator):
    """Remove the selected segment from the sequence list"""

    bl_idname = "lamp.sequence_remove"
    bl_label = "Remove Segment"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        sequence = _sequence(context)
        return 0 <= sequence.index < len(sequence.items)

    def execute(self, context):
        sequence = _sequence(context)
        sequence.items.remove(sequence.index)
        sequence.index = min(sequence.index, len(sequence.items) - 1)
        return {"FINISHED"}


def sequence_source(context) -> tuple[list[sequence_motion.Segment], int, bool]:
    """(segments, first frame, from markers): the prompt markers when there are any, else the list."""
    scene = context.scene
    if sequence_motion.prompt_markers(scene):
        segments, first = sequence_motion.marker_segments(scene)
        return segments, first, True
    return sequence_motion.list_segments(_sequence(context).items), scene.frame_start, False


class LAMP_OT_generate_sequence(_BackendOperator, bpy.types.Operator):
    """Generate one continuous action of several prompts: the timeline markers named by prompts (each
    from its frame to the next marker, the last to the scene's end), or the Sequence list. On the
    target armature (a new SMPL-style one when there is none); the scene is set to 20 fps"""

    bl_idname = "lamp.generate_sequence"
    bl_label = "Generate Sequence"
    bl_options = {"REGISTER", "UNDO"}

    def prepare(self, context) -> Prepared:
        settings = _settings(context)
        segments, frame_start, from_markers = sequence_source(context)
        obj = motions.target_armature(context, settings.target)
        target_name = obj.name if obj is not None else None
        seed, options = int(settings.seed), _generation_options(settings)
        pairs = [(s.prompt, round(s.seconds, 4)) for s in segments]

        def work(client, job):
            def progress(state):
                done, total = int(state.get("done") or 0), int(state.get("total") or len(pairs))
                job.set_progress(
                    PROGRESS_START + PROGRESS_WIDTH * done / max(total, 1),
                    f"segment {min(done + 1, total)} of {total}" if done < total else "finishing",
                )

            return client.sequence(pairs, seed=seed, progress=progress, cancelled=lambda: job.cancelled, **options)

        def apply(context, response):
            if response is None:
                raise BackendError("the backend's sequence was cancelled; nothing changed")
            target = bpy.data.objects.get(target_name) if target_name else None
            if target_name and target is None:
                raise rig.RigError(f"the armature '{target_name}' was deleted while generating")
            recorded = {
                "guidance": response.get("guidance", options["guidance"]),
                "iterations": response.get("iterations", options["iterations"]),
                "foot_lock": bool(response.get("foot_lock", options["foot_lock"])),
                "sequence_source": "markers" if from_markers else "list",
            }
            armature, action = sequence_motion.apply_sequence(
                context, target, response, frame_start, recorded, keep_scene_range=from_markers
            )
            frames = int(action["lamp_frames"])
            return (
                f"generated '{action.name}' on '{armature.name}': {len(pairs)} segment(s), {frames} frames from "
                f"frame {frame_start} (scene set to {int(skeleton_data.FPS)} fps)"
            )

        asked = limits.sequence_asked(pairs, options)
        return Prepared("Generating sequence", work, apply, with_job=True, asked=tuple(asked))


class LAMP_PT_sequence(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "LaMP"
    bl_idname = "LAMP_PT_sequence"
    bl_label = "Sequence"
    bl_parent_id = "LAMP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        markers = sequence_motion.prompt_markers(scene)
        if markers:
            box = layout.box()
            box.label(
                text=f"{len(markers)} prompt marker(s), frame {markers[0].frame} to {scene.frame_end}",
                icon="MARKER_HLT",
            )
            for marker in markers[:8]:
                box.label(text=f"{marker.frame}: {marker.name}")
            if len(markers) > 8:
                box.label(text=f"... and {len(markers) - 8} more")
        else:
            layout.label(text="No prompt markers: the list below", icon="INFO")
            sequence = _sequence(context)
            row = layout.row()
            row.template_list("LAMP_UL_sequence", "", sequence, "items", sequence, "index", rows=4)
            column = row.column(align=True)
            column.operator("lamp.sequence_add", text="", icon="ADD")
            column.operator("lamp.sequence_remove", text="", icon="REMOVE")
            total = sum(item.seconds for item in sequence.items)
            layout.label(text=f"{len(sequence.items)} segment(s), {total:.1f} s", icon="TIME")
        layout.operator("lamp.generate_sequence", icon="SEQUENCE")
        layout.label(text="Seed, Foot Lock, Target: from Text to Motion", icon="INFO")


CLASSES = (
    LampSequenceItem,
    LampSequenceSettings,
    LAMP_UL_sequence,
    LAMP_OT_sequence_add,
    LAMP_OT_sequence_remove,
    LAMP_OT_generate_sequence,
    LAMP_PT_sequence,
)


def register() -> None:
    bpy.types.Scene.lamp_sequence = bpy.props.PointerProperty(type=LampSequenceSettings)


def unregister() -> None:
    del bpy.types.Scene.lamp_sequence
