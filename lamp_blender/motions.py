"""Backend answers into the file, on the main thread: generated samples become actions on an
armature, actions become joints for captioning, search and the library. Shared by the operators and
the batch script. Everything that can fail is checked before the file is touched."""

from __future__ import annotations

import re

import numpy as np

from . import action_compat, limits, rig, skeleton_data

UNKNOWN_WARNING = "the model may not know this motion"  # as backend.calibration words it
MAX_NAME_CHARS = 32  # short enough to read in the sidebar's action menu
MAX_NAME_BYTES = 40  # Blender names hold 63 bytes: room for " #12345 (99)"
MIN_FRAMES = 2


def action_name(prompt: str, seed: int | None = None) -> str:
    """ "a person walks forward #3" (prompt cut at a word, the seed when given)."""
    text = re.sub(r"\s+", " ", prompt).strip()
    if len(text) > MAX_NAME_CHARS:
        head = text[: MAX_NAME_CHARS + 1]  # a space just after the limit ends a whole word
        text = head.rsplit(" ", 1)[0] if " " in head.lstrip() else text[:MAX_NAME_CHARS]
    while len(text.encode("utf-8")) > MAX_NAME_BYTES:
        text = text[:-1]
    text = text.rstrip(" ,.;:-") or text
    return text if seed is None else f"{text} #{seed}"


def unique_action_name(prompt: str, seed: int | None, several: bool, taken) -> str:
    """A name no action in `taken` has, so Blender never appends ".001": the prompt's short name,
    with "#seed" for one of several samples or when the plain name is taken, then " (2)", " (3)", ..."""
    taken = set(taken)
    candidates = [action_name(prompt, seed)] if several and seed is not None else [action_name(prompt)]
    if seed is not None and not several:
        candidates.append(action_name(prompt, seed))
    for name in candidates:
        if name not in taken:
            return name
    number = 2
    while f"{candidates[-1]} ({number})" in taken:
        number += 1
    return f"{candidates[-1]} ({number})"


def describe_actions(actions) -> str:
    """The actions of one request for a one-line report, however many: "'walk'", "'walk #0', 'walk #1'",
    or "'walk #3' and 15 more (seeds 0 to 15)"."""
    names = [f"'{action.name}'" for action in actions]
    if len(names) <= 3:
        return ", ".join(names)
    seeds = [int(action["lamp_seed"]) for action in actions if "lamp_seed" in action.keys()]
    span = f" (seeds {min(seeds)} to {max(seeds)})" if len(seeds) == len(names) else ""
    return f"{names[0]} and {len(names) - 1} more{span}"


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


def sample_matches(response: dict) -> list[float | None]:
    """Each sample's LaMP match to its prompt ("match") of a /v1/generate or /v1/inpaint answer, None
    where a sample has none (an older backend); ValueError for one that is not a number."""
    out = []
    for index, sample in enumerate(response.get("samples") or ()):
        value = sample.get("match") if isinstance(sample, dict) else None
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"sample {index} of the backend's answer has a match that is not a number: {value!r}")
        out.append(None if value is None else float(value))
    return out


def match_threshold(response: dict) -> float | None:
    """The bundle's calibrated match threshold an answer carries (None: not calibrated)."""
    value = response.get("match_threshold") if isinstance(response, dict) else None
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def count_hold(response: dict) -> dict | None:
    """The "count_hold" of a /v1/generate answer ({held, reason, estimated_seconds, ...}: whether the
    backend made a counted prompt at its estimated length, then continued it in its end state), None
    when it has none (no length asked for, an older backend); ValueError when malformed."""
    hold = response.get("count_hold") if isinstance(response, dict) else None
    if hold is None:
        return None
    if not isinstance(hold, dict) or not isinstance(hold.get("held"), bool) or not isinstance(hold.get("reason"), str):
        raise ValueError(f"the backend's count_hold is malformed: {hold!r}")
    return hold


def count_hold_settings(hold: dict | None) -> dict:
    """What an action records of a count hold (as lamp_<key>): whether it was held, why, and the
    length estimate it was held at; nothing when the answer had none."""
    if hold is None:
        return {}
    estimate = hold.get("estimated_seconds")
    return {
        "count_held": bool(hold["held"]),
        "count_hold": str(hold["reason"]),
        "estimated_seconds": float(estimate)
        if isinstance(estimate, (int, float)) and not isinstance(estimate, bool)
        else None,
    }


def low_match(action) -> tuple[float, float] | None:
    """(match, threshold) when the action's "lamp_match" is below the "lamp_match_threshold" it was
    generated under (the model may not know its motion), else None."""
    if action is None or "lamp_match" not in action.keys() or "lamp_match_threshold" not in action.keys():
        return None
    match, threshold = float(action["lamp_match"]), float(action["lamp_match_threshold"])
    return (match, threshold) if match < threshold else None


def match_warning(actions) -> str | None:
    """One line naming the actions whose match is low, or None when there is none."""
    low = [(action.name, low_match(action)) for action in actions]
    low = [(name, values) for name, values in low if values is not None]
    if not low:
        return None
    names = ", ".join(f"'{name}' ({match:.2f})" for name, (match, _) in low)
    return f"{UNKNOWN_WARNING}: LaMP's match of {names} is below the bundle's calibrated {low[0][1][1]:.2f}"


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


def apply_samples(
    context,
    obj,
    samples: list[tuple[int | None, np.ndarray]],
    prompt: str,
    settings: dict,
    matches: list[float | None] | None = None,
    threshold: float | None = None,
    name: str | None = None,
):
    """One action per (seed, joints (T, 22, 3)) sample on `obj` (None: a new SMPL-style armature),
    named from `name` (default the prompt; unique_action_name), fake user set, with the prompt, seed (unless None) and `settings` as custom
    properties, and each sample's LaMP match to the prompt (`matches`) as "lamp_match" with the
    bundle's calibrated `threshold` as "lamp_match_threshold" (what `low_match` compares); the first
    is assigned and the scene set to 20 fps over its frames. Returns (armature, actions)."""
    if matches is not None and len(matches) != len(samples):
        raise ValueError(f"{len(matches)} matches for {len(samples)} samples")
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
        unique = unique_action_name(name or prompt, seed, several, context.blend_data.actions.keys())
        action = rig.write_motion(obj, bone_map, motion, unique, assign=False)
        action["lamp_prompt"] = prompt
        if seed is not None:
            action["lamp_seed"] = int(seed)
        action["lamp_frames"] = int(len(joints))
        action["lamp_fps"] = float(skeleton_data.FPS)
        for key, value in settings.items():
            if value is not None:
                action[f"lamp_{key}"] = value
        match = matches[len(actions)] if matches is not None else None
        if match is not None:
            action["lamp_match"] = float(match)
            if threshold is not None:
                action["lamp_match_threshold"] = float(threshold)
        actions.append(action)
    action_compat.assign(obj, actions[0])
    rig.set_scene_rate(context.scene, max(len(j) for _, j in samples))
    return obj, actions


def action_joints(obj, action=None) -> np.ndarray:
    """(T, 22, 3) joints of `action` (default the active one) on `obj` at 20 fps, its first 196
    frames (the most the backend takes; the rest is not even read); RigError for rigs or actions it
    cannot read."""
    joints = rig.read_joints(obj, action, max_frames=limits.MAX_FRAMES)
    if len(joints) < MIN_FRAMES:
        raise rig.RigError(
            f"the action '{(action or action_compat.active_action(obj)).name}' has "
            f"{len(joints)} frame; at least {MIN_FRAMES} are needed"
        )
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
