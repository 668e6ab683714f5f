"""Operators that need no backend: build the SMPL-style armature (and its mannequin), import joints
files as actions, export an action as joints. Bad input is reported (self.report) and leaves the
file unchanged."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import bpy
import numpy as np

from . import action_compat, rig, skeleton_data


def _active_armature(context):
    obj = context.active_object
    return obj if obj is not None and obj.type == "ARMATURE" else None


def _load_joints(path: str) -> np.ndarray:
    """(M, T, 22, 3) joints from a .npy file of (T, 22, 3) or (M, T, 22, 3); ValueError naming the file."""
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot read {path}: {error}") from None
    if array.ndim == 3:
        array = array[None]
    if array.ndim != 4 or array.shape[2:] != (skeleton_data.NUM_JOINTS, 3) or array.shape[1] < 1:
        raise ValueError(
            f"{path}: expected joints of shape (T, {skeleton_data.NUM_JOINTS}, 3) or "
            f"(M, T, {skeleton_data.NUM_JOINTS}, 3), got {array.shape}"
        )
    if not np.issubdtype(array.dtype, np.number) or not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: joints must be finite numbers")
    return array.astype(np.float64)


def save_npy_atomic(path: str, array: np.ndarray) -> None:
    """Write `array` to `path` via a temporary file in the same folder (no half-written files)."""
    folder = os.path.dirname(os.path.abspath(path))
    handle, temp = tempfile.mkstemp(suffix=".npy", dir=folder)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.save(stream, array)
        os.replace(temp, path)
    except BaseException:
        if os.path.exists(temp):
            os.unlink(temp)
        raise


class LAMP_OT_create_armature(bpy.types.Operator):
    """Add an SMPL-style 22-bone armature that LaMP motion drives directly, at the 3D cursor, with a
    mannequin body skinned to it"""

    bl_idname = "lamp.create_armature"
    bl_label = "Create SMPL Armature"
    bl_options = {"REGISTER", "UNDO"}

    mannequin: bpy.props.BoolProperty(
        name="Mannequin",
        default=True,
        description="Add a low-poly body that follows the bones (vertex groups and an Armature modifier)",
    )

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT"

    def execute(self, context):
        obj = rig.create_smpl_armature(context, mannequin=self.mannequin)
        self.report({"INFO"}, f"created armature '{obj.name}'")
        return {"FINISHED"}


class LAMP_OT_import_joints(bpy.types.Operator):
    """Load joint positions (.npy, (T, 22, 3) or (M, T, 22, 3), HumanML3D axes) onto the active
    humanoid armature as one action per motion; the scene is set to 20 fps"""

    bl_idname = "lamp.import_joints"
    bl_label = "Import Joints (.npy)"
    bl_options = {"REGISTER", "UNDO"}

    filepath: bpy.props.StringProperty(subtype="FILE_PATH")
    filter_glob: bpy.props.StringProperty(default="*.npy", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT"

    def invoke(self, context, event):
        if self.filepath:  # a path given by a script: no file browser (also what -b needs)
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _active_armature(context)
        try:
            if obj is None:
                raise rig.RigError("select an armature (the active object is not one)")
            rig.humanoid_bone_map(obj)
            if not self.filepath:
                raise ValueError("no file given")
            motions = _load_joints(bpy.path.abspath(self.filepath))
            stem = Path(self.filepath).stem
            # every motion is retargeted before anything is written, so a failure changes nothing
            names = [stem] if len(motions) == 1 else [f"{stem}_{i}" for i in range(len(motions))]
            retargeted = [rig.motion_for_rig(obj, joints) for joints in motions]
        except (rig.RigError, ValueError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        actions = [
            rig.write_motion(obj, bone_map, motion, name, assign=False)
            for (bone_map, motion), name in zip(retargeted, names)
        ]
        for action in actions:
            action["lamp_source"] = os.path.abspath(bpy.path.abspath(self.filepath))
        action_compat.assign(obj, actions[0])
        rig.set_scene_rate(context.scene, motions.shape[1])
        self.report(
            {"INFO"}, f"imported {len(actions)} action(s) onto '{obj.name}': {', '.join(a.name for a in actions)}"
        )
        return {"FINISHED"}


class LAMP_OT_export_joints(bpy.types.Operator):
    """Write the active armature's action as joint positions (.npy, (T, 22, 3) float32, HumanML3D axes)"""

    bl_idname = "lamp.export_joints"
    bl_label = "Export Joints (.npy)"

    filepath: bpy.props.StringProperty(subtype="FILE_PATH")
    filter_glob: bpy.props.StringProperty(default="*.npy", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return context.mode in {"OBJECT", "POSE"}

    def invoke(self, context, event):
        if self.filepath:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _active_armature(context)
        try:
            if obj is None:
                raise rig.RigError("select an armature (the active object is not one)")
            if not self.filepath:
                raise ValueError("no file given")
            path = bpy.path.abspath(self.filepath)
            if not path.endswith(".npy"):
                path += ".npy"
            joints = rig.read_joints(obj)
            save_npy_atomic(path, joints.astype(np.float32))
        except (rig.RigError, ValueError, OSError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self.report({"INFO"}, f"wrote {joints.shape[0]} frames to {path}")
        return {"FINISHED"}


CLASSES = (LAMP_OT_create_armature, LAMP_OT_import_joints, LAMP_OT_export_joints)
