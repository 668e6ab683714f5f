"""The Follow Path sub-panel of the LaMP sidebar: locomotion along a curve, as one action.

Select the armature (or set the Text to Motion panel's Target) and a Bezier or NURBS curve, type
the locomotion ("a person walks", "someone jogs", "an old man walks slowly") and press Follow Path:
the curve is sampled in world space (path_motion.curve_world_points), sent to the backend's path
job, which generates as much of the prompt as the curve's length needs, warps it onto the curve and
foot-locks it, and ONE action is keyed on the armature from frame 1, with the prompt and the curve's
name stored on it. Like every backend operator it runs as a Job: non-blocking in the UI, with
progress per step (the speed probe, then each segment) and Esc or the panel's Cancel button to
cancel (the backend stops too), blocking under -b and from scripts; cancelled or failed, it leaves
the file as it was. Seed, Foot Lock and the guidance settings are the Text to Motion panel's.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import limits, path_motion, rig, skeleton_data, ui_text
from .backend_operators import Prepared, _BackendOperator, _generation_options, _settings
from .client import BackendError

# the progress bar's share for the backend's steps: the job itself reports 0.1 .. 0.3 before, 0.9 after
PROGRESS_START, PROGRESS_WIDTH = 0.3, 0.6


class LampPathSettings(bpy.types.PropertyGroup):
    prompt: bpy.props.StringProperty(
        name="Locomotion",
        default="a person walks",
        description="How the character goes along the curve: a walk, a jog, a run (it must travel)",
    )


def _path_settings(context):
    return context.scene.lamp_path


def path_armature(context):
    """The armature to animate: the Text to Motion panel's Target, else the active object when it is
    an armature, else the only selected armature; None when there is none."""
    chosen = _settings(context).target
    if chosen is not None and chosen.type == "ARMATURE":
        return chosen
    active = context.active_object
    if active is not None and active.type == "ARMATURE":
        return active
    selected = [obj for obj in (getattr(context, "selected_objects", None) or ()) if obj.type == "ARMATURE"]
    return selected[0] if len(selected) == 1 else None


def path_curve(context):
    """The curve to follow: the active object when it is a selected curve, else the only selected
    curve; None when there is none (or several and none active)."""
    active = context.active_object
    if path_motion.is_path_curve(active) and active.select_get():
        return active
    selected = [obj for obj in (getattr(context, "selected_objects", None) or ()) if path_motion.is_path_curve(obj)]
    return selected[0] if len(selected) == 1 else None


class LAMP_OT_follow_path(_BackendOperator, bpy.types.Operator):
    """Generate locomotion along the selected curve (Bezier or NURBS) as one new action on the armature
    (the Target, or the selected armature): as long as the curve needs, warped onto it and foot-locked;
    the scene is set to 20 fps"""

    bl_idname = "lamp.follow_path"
    bl_label = "Follow Path"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        message = None
        if path_armature(context) is None:
            message = "select the armature to animate (or set the Target in Text to Motion)"
        elif path_curve(context) is None:
            message = "select a Bezier or NURBS curve: the path to follow"
        if message is not None:
            if hasattr(cls, "poll_message_set"):
                cls.poll_message_set(message)
            return False
        return True

    def prepare(self, context) -> Prepared:
        prompt = _path_settings(context).prompt.strip()
        if not prompt:
            raise ValueError('the locomotion prompt is empty: say how to go along the curve ("a person walks")')
        armature, curve = path_armature(context), path_curve(context)
        if armature is None or curve is None:
            raise rig.RigError("select an armature and a Bezier or NURBS curve to follow")
        rig.humanoid_bone_map(armature)
        origin = np.array(armature.matrix_world, dtype=np.float64)[:3, 3]
        points = path_motion.checked_path(path_motion.curve_world_points(context, curve), origin)
        settings = _settings(context)
        seed, options = int(settings.seed), _generation_options(settings)
        armature_name, curve_name = armature.name, curve.name

        def work(client, job):
            def progress(state):
                done, total = int(state.get("done") or 0), max(int(state.get("total") or 1), 1)
                step = "the speed probe" if done == 0 else f"segment {min(done, total - 1)} of {total - 1}"
                job.set_progress(PROGRESS_START + PROGRESS_WIDTH * done / total, step if done < total else "finishing")

            return client.follow_path(
                prompt, points, seed=seed, progress=progress, cancelled=lambda: job.cancelled, **options
            )

        def apply(context, response):
            if response is None:
                raise BackendError("the backend's path was cancelled; nothing changed")
            target = bpy.data.objects.get(armature_name)
            if target is None:
                raise rig.RigError(f"the armature '{armature_name}' was deleted while generating")
            recorded = {
                "guidance": response.get("guidance", options["guidance"]),
                "iterations": response.get("iterations", options["iterations"]),
                "foot_lock": bool(response.get("foot_lock", options["foot_lock"])),
            }
            action = path_motion.apply_path(context, target, response, prompt, curve_name, recorded)
            short = "" if action["lamp_path_reached_end"] else "; the motion ends before the curve does"
            return (
                f"'{action.name}' on '{armature_name}' along '{curve_name}': {action['lamp_path_length']:.1f} m "
                f"at {action['lamp_path_speed']:.2f} m/s, {int(action['lamp_frames'])} frames (scene set to "
                f"{int(skeleton_data.FPS)} fps){short}"
            )

        asked = limits.path_asked(prompt, len(points), path_motion.backend_ground_length(points), options)
        return Prepared("Following path", work, apply, with_job=True, asked=tuple(asked))


class LAMP_PT_path(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "LaMP"
    bl_idname = "LAMP_PT_path"
    bl_label = "Follow Path"
    bl_parent_id = "LAMP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.prop(_path_settings(context), "prompt", text="")
        armature, curve = path_armature(context), path_curve(context)
        # names can be long: wrapped to the sidebar, never cut
        ui_text.label_wrapped(
            layout,
            context,
            f"Armature: {armature.name}" if armature is not None else "Select an armature",
            icon="ARMATURE_DATA" if armature is not None else "ERROR",
        )
        ui_text.label_wrapped(
            layout,
            context,
            f"Curve: {curve.name}" if curve is not None else "Select a curve",
            icon="CURVE_DATA" if curve is not None else "ERROR",
        )
        layout.operator("lamp.follow_path", icon="CURVE_PATH")
        ui_text.label_wrapped(layout, context, "Seed, Foot Lock: above", icon="INFO")


CLASSES = (LampPathSettings, LAMP_OT_follow_path, LAMP_PT_path)


def register() -> None:
    bpy.types.Scene.lamp_path = bpy.props.PointerProperty(type=LampPathSettings)


def unregister() -> None:
    del bpy.types.Scene.lamp_path
