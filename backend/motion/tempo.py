"""Playing a motion faster or slower: the same movement in fewer or more frames.

`retime_joints` resamples global joint positions (T, J, 3) in time by linear interpolation: at speed
s > 1 the clip plays s times faster and lasts about T / s frames, at s < 1 slower. Every joint
follows the same path, so counts of steps, jumps or claps are unchanged while the period of each
changes; the velocities HumanML3D's features hold scale with s.

`retime_features` does it for HumanML3D features: recover the joints, resample them, and run
HumanML3D's processing again (`features_from_joints`), so every block of the result (root and joint
velocities, rotations, foot contacts) is consistent with the resampled motion. Recovery (with the
frame after the last, `extrapolate_last_frame`) followed by processing reproduces a clip's features
to within 1e-5, so speed 1 returns them, and their length, unchanged.
"""

from __future__ import annotations

import numpy as np

from backend.motion.features import extrapolate_last_frame, features_from_joints, validate_features
from backend.motion.skeleton import Skeleton, get_skeleton


def retimed_length(frames: int, speed: float) -> int:
    """Frames of a `frames`-frame clip played at `speed` (at least 2)."""
    if not np.isfinite(speed) or speed <= 0:
        raise ValueError(f"speed must be a positive number; got {speed}")
    return max(2, int(round(frames / speed)))


def retime_joints(joints: np.ndarray, speed: float, frames: int | None = None) -> np.ndarray:
    """(T', J, 3) joints (T, J, 3) played at `speed`: T' = `frames`, default `retimed_length(T, speed)`;
    the first and last frames stay where they were (the clip's start and end poses are kept)."""
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[-1] != 3 or len(joints) < 2:
        raise ValueError(f"joints must have shape (T >= 2, J, 3); got {joints.shape}")
    out_frames = retimed_length(len(joints), speed) if frames is None else int(frames)
    if out_frames < 2:
        raise ValueError(f"a retimed clip needs at least 2 frames; got {out_frames}")
    times = np.linspace(0.0, len(joints) - 1, out_frames)
    before = np.floor(times).astype(int).clip(0, len(joints) - 2)
    weight = (times - before)[:, None, None]
    return (1.0 - weight) * joints[before] + weight * joints[before + 1]


def retime_features(features: np.ndarray, speed: float, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T', D) HumanML3D features (T, D) of the motion played at `speed`, T' = retimed_length(T, speed)."""
    skel = get_skeleton(skeleton)
    features = validate_features(features, skel)
    if len(features) < 2:
        raise ValueError(f"features must have at least 2 frames to retime; got {len(features)}")
    # T feature frames describe T + 1 joint frames, and processing turns T' + 1 back into T'
    joints = extrapolate_last_frame(features, skel)
    return features_from_joints(retime_joints(joints, speed, retimed_length(len(features), speed) + 1), skel)
