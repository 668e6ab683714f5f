"""Physical plausibility measures of a motion (numpy only, pure functions).

Every function takes joints (T, 22, 3): global positions in HumanML3D's t2m joint order
(backend.motion.skeleton.T2M), metres, Y up, the floor at y = 0, `fps` frames per second (20 for
HumanML3D). Joints 7, 8 are the left / right ankle and 10, 11 the left / right toe ("foot").
HumanML3D's 263-dim features carry foot contacts at 259:263 (left ankle, left toe, right ankle,
right toe), one row fewer than the joints they were computed from: row t is the frame pair
(t, t + 1). (A data set's saved new_joints are recovered from its new_joint_vecs, so those two
files have the same number of rows, row t of each being frame t.)

Horizontal means the XZ plane. Speeds are per frame pair: |x[t + 1] - x[t]| * fps.

- planted_foot_sliding: median horizontal speed (m/s) of the ankles and toes while planted.
- foot_skating_ratio: GMD's foot skating ratio (Karunratanakul et al., Guided Motion Diffusion).
- ground_penetration_cm: mean depth of the lowest joint below the floor, over frames below it.
- floating_cm: mean height of the lowest joint above a 5 cm tolerance while a contact is claimed.
- jitter: mean joint jerk magnitude (m/s^3).
- bone_cv: mean over the 21 bones of the bone length's coefficient of variation.
- plausibility: all of them in one dict; summarise: [mean, 95% CI half-width] per key.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from backend.motion.skeleton import T2M

FOOT_JOINTS = (7, 8, 10, 11)  # left ankle, right ankle, left toe, right toe
TOE_JOINTS = (10, 11)  # GMD's "feet": left, right toe
PLANTED_TOLERANCE = 0.025  # m above the joint's own lowest height in the clip
SKATING_HEIGHT = 0.05  # m, GMD's thresh_height
SKATING_SPEED = 0.5  # m/s, GMD's thresh_vel
SKATING_WINDOW = 5  # frames, GMD's avg_window
FLOATING_TOLERANCE = 0.05  # m
CONTACT_THRESHOLD = 0.5
KEYS = ("foot_sliding", "foot_skating", "penetration_cm", "floating_cm", "jitter", "bone_cv")


def _joints(joints: np.ndarray, min_frames: int = 1) -> np.ndarray:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (T2M.num_joints, 3):
        raise ValueError(f"joints: expected shape (T, {T2M.num_joints}, 3), got {joints.shape}")
    if len(joints) < min_frames:
        raise ValueError(f"joints: need at least {min_frames} frames, got {len(joints)}")
    if not np.isfinite(joints).all():
        raise ValueError("joints contains NaN or inf")
    return joints


def _horizontal_speed(positions: np.ndarray, fps: float) -> np.ndarray:
    """(T-1, ...) horizontal speed (m/s) between consecutive frames of positions (T, ..., 3)."""
    step = positions[1:] - positions[:-1]
    return np.hypot(step[..., 0], step[..., 2]) * fps


def planted_speeds(joints: np.ndarray, fps: float = 20.0) -> dict[int, np.ndarray]:
    """Per foot joint (7, 8, 10, 11): the horizontal speeds (m/s) of its planted frame pairs.

    A frame pair (t, t + 1) is planted for joint j when j is within PLANTED_TOLERANCE (2.5 cm) of
    its own lowest height in the clip in BOTH frames t and t + 1. Requiring both frames keeps the
    lift-off and touch-down pairs (the foot leaving or reaching the floor mid-pair, which move
    fast for a real reason) out of the planted set.
    """
    joints = _joints(joints, min_frames=2)
    result = {}
    for j in FOOT_JOINTS:
        height = joints[:, j, 1]
        low = height <= height.min() + PLANTED_TOLERANCE
        planted = low[:-1] & low[1:]
        result[j] = _horizontal_speed(joints[:, j], fps)[planted]
    return result


def planted_foot_sliding(joints: np.ndarray, fps: float = 20.0, per_joint: bool = False) -> float | dict[int, float]:
    """Median horizontal speed (m/s) of the ankles and toes (joints 7, 8, 10, 11) while planted.

    Planted frame pairs are those of `planted_speeds`: the joint within 2.5 cm of its own lowest
    height in the clip in both frames of the pair (the joint's own minimum, so a clip need not
    have its floor exactly at y = 0). The clip's figure is the median of all (joint, planted frame
    pair) speeds pooled over the four joints, so a joint that is planted longer weighs more.
    Real mocap walks read about 0.05 m/s; a foot that stays put reads 0.

    per_joint: return {joint: median speed} instead (NaN for a joint with no planted pair).
    Returns NaN when no joint has a planted pair (only possible for a clip whose every joint's
    lowest frame is isolated, e.g. 2-frame clips moving vertically).
    """
    speeds = planted_speeds(joints, fps)
    if per_joint:
        return {j: float(np.median(s)) if len(s) else math.nan for j, s in speeds.items()}
    pooled = np.concatenate(list(speeds.values()))
    return float(np.median(pooled)) if len(pooled) else math.nan


def _centred_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean over `window` (odd) frames centred on each frame, zero outside the signal (last axis).

    The same as scipy.ndimage.uniform_filter1d(values, window, mode="constant", origin=0), which
    GMD uses: near the ends the missing neighbours count as zero speed.
    """
    half = window // 2
    padded = np.pad(values, [(0, 0)] * (values.ndim - 1) + [(half, half)])
    cumulative = np.concatenate([np.zeros(values.shape[:-1] + (1,)), np.cumsum(padded, axis=-1)], axis=-1)
    return (cumulative[..., window:] - cumulative[..., :-window]) / window


def foot_skating_ratio(joints: np.ndarray, fps: float = 20.0) -> float:
    """GMD's foot skating ratio: the fraction of frame pairs in which a foot skates.

    As guided-motion-diffusion's `calculate_skating_ratio` (Karunratanakul et al. 2023), for the
    toes (joints 10, 11), Y up, on the heights as given (absolute, floor at y = 0):
    - horizontal speed per frame pair t = (t, t + 1): |xz[t + 1] - xz[t]| * fps (T - 1 values);
    - its 5-frame average: the mean of the speeds of pairs t - 2 .. t + 2, missing pairs beyond the
      clip's ends counting as 0 (GMD's uniform_filter1d with mode="constant");
    - a foot is in contact in pair t when its height is below 0.05 m in both frames t and t + 1;
    - it skates in pair t when in contact and both its speed and its 5-frame average exceed
      0.5 m/s; the two feet are OR-ed per pair;
    - the ratio is the number of skating pairs over the T - 1 pairs of the clip. (GMD divides by
      the padded batch length - 1; for one unpadded clip that is T - 1.)
    GMD hard-codes fps = 20; `fps` here scales the speeds for other frame rates (the window stays
    5 frames, as GMD's).
    """
    joints = _joints(joints, min_frames=2)
    feet = joints[:, TOE_JOINTS]  # (T, 2, 3)
    speed = _horizontal_speed(feet, fps).T  # (2, T-1)
    average = _centred_mean(speed, SKATING_WINDOW)
    low = feet[:, :, 1].T < SKATING_HEIGHT  # (2, T)
    contact = low[:, :-1] & low[:, 1:]
    skating = contact & (speed > SKATING_SPEED) & (average > SKATING_SPEED)
    return float(np.mean(skating[0] | skating[1]))


def ground_penetration_cm(joints: np.ndarray) -> float:
    """Mean depth (cm) below the floor (y = 0) of each frame's lowest joint, over the frames in
    which it is below the floor; 0 when no frame is."""
    lowest = _joints(joints)[:, :, 1].min(axis=1)
    below = lowest < 0
    return float(-lowest[below].mean() * 100.0) if below.any() else 0.0


def floating_cm(joints: np.ndarray, contacts: np.ndarray) -> float:
    """Mean height (cm) of each frame's lowest joint above a 5 cm tolerance (max(0, y - 0.05 m)),
    over the frames in which the contacts say a foot is planted; 0 when no frame is.

    contacts: (T - 1, 4) HumanML3D foot-contact channels (features[:, 259:263], or
    features.foot_contacts(joints)); row t describes the pair (t, t + 1) and is read as frame t.
    A (T, 4) array (the contacts of a data set's new_joint_vecs file beside its new_joints file,
    which has as many rows) is read frame by frame. A frame is
    planted when any of its four channels exceeds 0.5. The floor is y = 0; a frame whose lowest
    joint is within 5 cm of it counts as 0 (not floating), so the figure blends how often and how
    high the body hovers while it claims a contact.
    """
    joints = _joints(joints)
    contacts = np.asarray(contacts, dtype=np.float64)
    if contacts.ndim != 2 or contacts.shape[1] != 4 or len(contacts) not in (len(joints) - 1, len(joints)):
        raise ValueError(f"contacts: expected shape ({len(joints) - 1}, 4) or ({len(joints)}, 4), got {contacts.shape}")
    planted = (contacts > CONTACT_THRESHOLD).any(axis=1)
    if not planted.any():
        return 0.0
    lowest = joints[: len(contacts), :, 1].min(axis=1)
    return float(np.maximum(lowest[planted] - FLOATING_TOLERANCE, 0.0).mean() * 100.0)


def jitter(joints: np.ndarray, fps: float = 20.0) -> float:
    """Mean joint jerk magnitude (m/s^3): the third finite difference of every joint's position
    x[t + 3] - 3 x[t + 2] + 3 x[t + 1] - x[t], times fps^3, its norm per joint per frame (T - 3
    frames), the mean over all joints and frames. 0 for clips shorter than 4 frames."""
    joints = _joints(joints)
    if len(joints) < 4:
        return 0.0
    jerk = np.diff(joints, n=3, axis=0) * fps**3
    return float(np.linalg.norm(jerk, axis=-1).mean())


def bone_cv(joints: np.ndarray) -> float:
    """Mean over the 21 bones (each joint with its parent) of the bone length's coefficient of
    variation within the clip: population std / mean of its length over the frames."""
    joints = _joints(joints)
    parents = np.asarray(T2M.parents)
    lengths = np.linalg.norm(joints[:, 1:] - joints[:, parents[1:]], axis=-1)  # (T, 21)
    mean = lengths.mean(axis=0)
    cv = np.divide(lengths.std(axis=0), mean, out=np.zeros_like(mean), where=mean > 0)
    return float(cv.mean())


def plausibility(joints: np.ndarray, contacts: np.ndarray | None = None, fps: float = 20.0) -> dict:
    """All the measures of one clip: foot_sliding (m/s), foot_skating (ratio), penetration_cm,
    floating_cm (None when contacts is None), jitter (m/s^3), bone_cv."""
    joints = _joints(joints, min_frames=2)
    return {
        "foot_sliding": planted_foot_sliding(joints, fps),
        "foot_skating": foot_skating_ratio(joints, fps),
        "penetration_cm": ground_penetration_cm(joints),
        "floating_cm": None if contacts is None else floating_cm(joints, contacts),
        "jitter": jitter(joints, fps),
        "bone_cv": bone_cv(joints),
    }


def summarise(results: Iterable[dict]) -> dict:
    """{key: [mean, 95% CI half-width]} over clips' `plausibility` dicts, the half-width being
    1.96 * std / sqrt(n) (population std; 0 for one clip). None and NaN values are left out;
    a key with no value gives [None, None]."""
    results = list(results)
    keys = list(KEYS) + [k for r in results for k in r if k not in KEYS]
    summary = {}
    for key in dict.fromkeys(keys):
        values = np.array([float(r[key]) for r in results if r.get(key) is not None and math.isfinite(float(r[key]))])
        if len(values) == 0:
            summary[key] = [None, None]
        else:
            summary[key] = [float(values.mean()), float(1.96 * values.std() / math.sqrt(len(values)))]
    return summary
