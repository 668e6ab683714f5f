"""Composing actions into a clip: per-family generators, blended transitions, leg-reach fitting,
forward kinematics, padding to the clip length limits and the KIT variant."""

from __future__ import annotations

import numpy as np

from backend.motion.skeleton import KIT, T2M, get_skeleton
from training.corpus.actions import (
    LOCOMOTION_FAMILIES,
    MAX_SECONDS,
    MIN_SECONDS,
    TEMPO_JITTER,
    TRANSITION_SECONDS,
    Sequence,
    SynthesizedMotion,
)
from training.corpus.synthesis.base import (
    Part,
    State,
    frames_for,
    gaussian_smooth,
    sample_person,
    smootherstep,
    standing_pelvis_height,
    still_part,
)
from training.corpus.synthesis.gait import locomotion, turn
from training.corpus.synthesis.gestures import GESTURES
from training.corpus.synthesis.kinematics import (
    ANKLE_SOLE,
    FOOT_PITCH_FLAT,
    LEFT,
    RIGHT,
    Pose,
    pose_to_joints,
)
from training.corpus.synthesis.kit import kit_from_t2m
from training.corpus.synthesis.whole_body import WHOLE_BODY

GENERATORS = {**{f: locomotion for f in LOCOMOTION_FAMILIES}, "turn": turn, **GESTURES, **WHOLE_BODY}

# channels blended across an action boundary (the feet are continuous by construction)
_BLENDED = ("pelvis", "yaw", "pitch", "roll", "spine", "head", "shrug", "wrist", "elbow_pole", "knee_pole")
BLEND_SECONDS = 0.35
SOFT_REACH, HARD_REACH = 0.985, 0.995
MAX_COMPRESSION = 1.25  # longest natural duration (x MAX_SECONDS) squeezed into a clip


def sole_offsets(skeleton: str = "t2m") -> dict[str, dict[int, float]]:
    """{"left": {joint: height above the sole when the foot stands flat}, "right": {...}} in the
    skeleton's unit: the ankle and toe joints (t2m) or ankle, mid-foot and toe joints (kit)."""
    sk = get_skeleton(skeleton)
    scale = sk.unit_scale
    drop = np.sin(FOOT_PITCH_FLAT)
    if sk.name == "t2m":
        return {
            "left": {7: ANKLE_SOLE, 10: ANKLE_SOLE - T2M.bone_lengths[10] * drop},
            "right": {8: ANKLE_SOLE, 11: ANKLE_SOLE - T2M.bone_lengths[11] * drop},
        }
    out = {}
    for side, (ankle, mid, toe) in (("left", (18, 19, 20)), ("right", (13, 14, 15))):
        a = ANKLE_SOLE * scale
        out[side] = {
            ankle: a,
            mid: a - KIT.bone_lengths[mid] * drop,
            toe: a - (KIT.bone_lengths[mid] + KIT.bone_lengths[toe]) * drop,
        }
    return out


def _blend_boundary(pose: Pose, boundary: int, frames: int) -> None:
    """Fade the jump in every blended channel at `boundary` out over the next `frames` frames."""
    n = min(frames, pose.frames - boundary)
    if n <= 0 or boundary == 0:
        return
    fade = 1.0 - smootherstep(np.arange(n) / frames)
    for name in _BLENDED:
        track = getattr(pose, name)
        # extrapolate the previous action's last velocity one frame to get its would-be value
        delta = track[boundary - 1] - track[boundary]
        step = track[boundary - 1] - track[boundary - 2] if boundary >= 2 else 0.0
        delta = delta + 0.5 * step
        track[boundary : boundary + n] += delta * fade.reshape((-1,) + (1,) * (track.ndim - 1))


def _fit_pelvis_height(pose: Pose, keep: np.ndarray, planted: np.ndarray) -> None:
    """Lower the pelvis wherever the legs could not reach their ankle targets: legs on the ground
    must reach exactly (HARD_REACH), swinging legs only softly (their foot may fall a little short
    of its arc rather than drag the body down). keep (T,): frames (flight) left as they are;
    planted (T, 2): which foot bears weight (planted, rolling onto its toe, heel strike)."""
    args = (pose.pelvis, pose.yaw, pose.ankle)
    angles = dict(pitch=pose.pitch, roll=pose.roll, per_leg=True)
    soft = np.where(
        planted, standing_pelvis_height(*args, SOFT_REACH, **angles), standing_pelvis_height(*args, 1.0, **angles)
    ).min(1)
    hard = np.where(planted, standing_pelvis_height(*args, HARD_REACH, **angles), np.inf).min(1)
    y = pose.pelvis[:, 1]
    lowered = np.where(keep, y, np.minimum(y, soft))
    smoothed = np.where(keep, lowered, gaussian_smooth(lowered, 1.2))
    pose.pelvis[:, 1] = np.minimum(smoothed, hard)


def _merge(intervals: list[tuple[int, int]]) -> list[tuple[int, int]]:
    merged: list[tuple[int, int]] = []
    for s, e in sorted(intervals):
        if e <= s:
            continue
        if merged and s <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], e))
        else:
            merged.append((s, e))
    return merged


def _resample(pose: Pose, contacts, keep, n_new: int):
    """Uniformly time-warp all tracks to n_new frames (pose tracks, not joints, so FK keeps bone
    lengths); planted intervals shrink inward so they stay constant."""
    n = pose.frames
    src = np.linspace(0.0, n - 1.0, n_new)
    out = {}
    for name in Pose.fields():
        track = getattr(pose, name)
        flat = track.reshape(n, -1)
        out[name] = np.stack([np.interp(src, np.arange(n), flat[:, i]) for i in range(flat.shape[1])], -1).reshape(
            (n_new,) + track.shape[1:]
        )
    ratio = (n_new - 1.0) / (n - 1.0)
    new_contacts = tuple(
        [(int(np.ceil(s * ratio)), int(np.floor((e - 1) * ratio)) + 1) for s, e in side] for side in contacts
    )
    new_keep = np.interp(src, np.arange(n), keep.astype(float)) > 0.5
    return Pose(**out), new_contacts, new_keep


def synthesize(sequence: Sequence, rng: np.random.Generator, skeleton: str = "t2m") -> SynthesizedMotion:
    """See training.corpus.actions.synthesize."""
    sk = get_skeleton(skeleton)
    fps = sk.fps
    person = sample_person(rng, TEMPO_JITTER)
    state = State.initial(person)
    parts: list[tuple[int, Part]] = []
    for index, action in enumerate(sequence.actions):
        if index > 0:
            pause = frames_for(TRANSITION_SECONDS * person.tempo * rng.uniform(0.6, 1.0), fps, 1)
            parts.append((index - 1, still_part(pause, state, person, rng, fps, 0.3)))
        part = GENERATORS[action.family](action, state, person, fps, rng)
        parts.append((index, part))
        state = part.end

    # The skeleton's bounds are on feature frames, and T joint frames give T-1 feature frames.
    min_frames = max(sk.min_frames, int(np.ceil(MIN_SECONDS * fps))) + 1
    max_frames = min(sk.max_frames, int(np.floor(MAX_SECONDS * fps))) + 1
    total = sum(p.frames for _, p in parts)
    if total < min_frames:
        missing = min_frames - total
        lead = missing // 2
        if lead:
            parts.insert(0, (0, still_part(lead, State.initial(person), person, rng, fps, 0.5)))
        if missing - lead:
            parts.append((len(sequence.actions) - 1, still_part(missing - lead, state, person, rng, fps, 0.5)))

    pose = Pose.concatenate([p.pose for _, p in parts])
    contacts = ([], [])
    keep = []
    grounded = []
    segments: list[list[int]] = []
    start = 0
    boundaries = []
    for index, part in parts:
        for side in (LEFT, RIGHT):
            contacts[side].extend((s + start, e + start) for s, e in part.contacts[side])
        keep.append(part.meta.get("keep_height", np.zeros(part.frames, dtype=bool)))
        grounded.append(part.meta.get("grounded", np.zeros((part.frames, 2), dtype=bool)))
        if segments and segments[-1][0] == index:
            segments[-1][2] = start + part.frames
        else:
            segments.append([index, start, start + part.frames])
        if start > 0:
            boundaries.append(start)
        start += part.frames
    keep = np.concatenate(keep)
    grounded = np.concatenate(grounded)
    for b in boundaries:
        _blend_boundary(pose, b, frames_for(BLEND_SECONDS, fps))
    contacts = (_merge(contacts[LEFT]), _merge(contacts[RIGHT]))

    if pose.frames > MAX_COMPRESSION * max_frames:
        raise ValueError(
            f"sequence {'>'.join(sequence.families)} lasts {pose.frames / fps:.1f} s, more than the "
            f"{MAX_SECONDS} s a clip may hold: check it with training.corpus.actions.fits"
        )
    if pose.frames > max_frames:
        # a rare slow performer: compress time a little instead of cutting the clip
        ratio = (max_frames - 1.0) / (pose.frames - 1.0)
        grounded = np.stack(
            [
                np.interp(
                    np.linspace(0, pose.frames - 1, max_frames), np.arange(pose.frames), grounded[:, k].astype(float)
                )
                > 0.5
                for k in (LEFT, RIGHT)
            ],
            1,
        )
        pose, contacts, keep = _resample(pose, contacts, keep, max_frames)
        segments = [[i, int(round(s * ratio)), int(round(e * ratio))] for i, s, e in segments]
        segments[-1][2] = max_frames
        segments[0][1] = 0
        for a, b in zip(segments[:-1], segments[1:]):
            b[1] = a[2]

    planted = grounded.copy()
    for side in (LEFT, RIGHT):
        for s, e in contacts[side]:
            planted[s:e, side] = True
    _fit_pelvis_height(pose, keep, planted)
    joints, _ = pose_to_joints(pose, T2M)
    if sk.name == "kit":
        joints = kit_from_t2m(joints, pose.ankle, sole_offsets("kit")["left"][20])
    contact_dict = {
        "left": [(int(s), int(e)) for s, e in contacts[LEFT]],
        "right": [(int(s), int(e)) for s, e in contacts[RIGHT]],
    }
    return SynthesizedMotion(
        joints=joints,
        fps=fps,
        contacts=contact_dict,
        segments=[tuple(s) for s in segments],
        sequence=sequence,
        skeleton=sk.name,
    )
