"""Backend answers into the file, on the main thread: generated samples become actions on an
armature, actions become joints for captioning, search and the library. Shared by the operators and
the batch script. Everything that can fail is checked before the file is touched."""

from __future__ import annotations

import re

import numpy as np

from . import action_compat, rig, skeleton_data

MAX_NAME_CHARS = 48  # Blender names hold 63 bytes; room for " #12345" and ".001"
MAX_FRAMES = 196  # what the backend accepts: 9.8 s at 20 fps
MIN_FRAMES = 2


def action_name(prompt: str, seed: int | None = None) -> str:
    """"a person walks forward #3" (prompt cut at a word, the seed when given)."""
    text = re.sub(r"\s+", " ", prompt).strip()
    if len(text) > MAX_NAME_CHARS:
        text = text[:MAX_NAME_CHARS].rsplit(" ", 1)[0] or text[:MAX_NAME_CHARS]
    return text if seed is None else f"{text} #{seed}"


def sample_joints(response: dict) -> list[tuple[int, np.ndarray]]:
    """[(seed, joints (T, 22, 3))] of a /v1/generate or /v1/inpaint answer; ValueError if malformed."""
    samples = response.get("samples") if isinstance(response, dict) else None
    if not samples:
        raise ValueError("the backend answered without samples")
    out = []
    for index, sample in enumerate(samples):
        joints = np.asarray(sample.get("joints"), dtype=np.float64)
        if joints.ndim != 3 or joints.shape[1:] != (skeleton_data.NUM_JOINTS, 3) or len(joints) < 1:
            raise ValueError(f"sample {index} of the backend's answer has joints of shape {joints.shape}")
        out.append((int(sample.get("seed", index)), joints))
    return out


def target_armature(context, chosen=None):
    """The armature to animate: the chosen one, else the active object if it is an armature, else
    None (a new SMPL-style armature is made once the motion is there). RigError if not humanoid."""
    obj = chosen if chosen is not None else context.active_object
    if obj is None or obj.type != "ARMATURE":
        if chosen is not None:
            raise rig.RigError(f"the target '{chosen.name}' is not an armature")
        return None
    rig.humanoid_bone_map(obj)
    return obj


def apply_samples(context, obj, samples: list[tuple[int | None, np.ndarray]], prompt: str, settings: dict):
    """One action per (seed, joints (T, 22, 3)) sample on `obj` (None: a new SMPL-style armature),
    named from the prompt, fake user set, with the prompt, seed (unless None) and `settings` as custom
    properties; the first is assigned and
    the scene set to 20 fps over its frames. Returns (armature, actions)."""
    created = None
    if obj is None:
        created = obj = rig.create_smpl_armature(context)
    try:
        retargeted = [rig.motion_for_rig(obj, joints) for _, joints in samples]  # may raise: nothing written yet
    except rig.RigError:
        if created is not None:
            rig.delete_armature(created)
        raise
    actions = []
    several = len(samples) > 1
    for (seed, joints), (bone_map, motion) in zip(samples, retargeted):
        action = rig.write_motion(obj, bone_map, motion, action_name(prompt, seed if several and seed is not None else None), assign=False)
        action["lamp_prompt"] = prompt
        if seed is not None:
            action["lamp_seed"] = int(seed)
        action["lamp_frames"] = int(len(joints))
        action["lamp_fps"] = float(skeleton_data.FPS)
        for key, value in settings.items():
            if value is not None:
                action[f"lamp_{key}"] = value
        actions.append(action)
    action_compat.assign(obj, actions[0])
    rig.set_scene_rate(context.scene, max(len(j) for _, j in samples))
    return obj, actions


def action_joints(obj, action=None) -> np.ndarray:
    """(T, 22, 3) joints of `action` (default the active one) on `obj` at 20 fps, its first 196
    frames (the most the backend takes; the rest is not even read); RigError for rigs or actions it
    cannot read."""
    joints = rig.read_joints(obj, action, max_frames=MAX_FRAMES)
    if len(joints) < MIN_FRAMES:
        raise rig.RigError(f"the action '{(action or action_compat.active_action(obj)).name}' has "
                           f"{len(joints)} frame; at least {MIN_FRAMES} are needed")
    return joints


def active_armature_action(context):
    """(armature, action) of the active humanoid armature; RigError naming what is missing."""
    obj = context.active_object
    if obj is None or obj.type != "ARMATURE":
        raise rig.RigError("select an armature (the active object is not one)")
    rig.humanoid_bone_map(obj)
    action = action_compat.active_action(obj)
    if action is None:
        raise rig.RigError(f"armature '{obj.name}' has no action to read")
    return obj, action


def library_id(name: str) -> str:
    """An id the backend's libraries accept ([A-Za-z0-9][A-Za-z0-9_.-]*) from an action name."""
    cleaned = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_.-") or "action"
    if not cleaned[0].isalnum():
        cleaned = "a" + cleaned
    return cleaned[:128]
