"""Pose tracks and the forward kinematics that turns them into t2m joint positions.

Every joint is placed as parent + bone_length x unit direction, so bone lengths equal the
skeleton's exactly whatever the pose. Torso, head and collars get their directions by rotating a
neutral standing posture (measured once from real mocap standing/walking frames, symmetrised)
by segment rotations; arms and legs are solved by analytic two-bone IK towards wrist / ankle
targets, the feet by a yaw and a pitch.

Angles are radians. Yaw is about +Y (positive = counter-clockwise seen from above = turning to
the character's left); pitch about the body's left axis (+X in the body frame; positive = leaning
forward); roll about the body's forward axis (positive = leaning to the character's right).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backend.motion.skeleton import T2M

# Neutral bone directions in the body frame (x = left, y = up, z = forward) for the bones the
# segment rotations place: hips below and beside the pelvis, a slightly forward spine, collars
# up and out, shoulders lateral, head a little forward of the neck.
_NEUTRAL = {
    1: (0.71, -0.70, -0.04),
    2: (-0.71, -0.70, -0.04),
    3: (0.0, 0.80, 0.60),
    6: (0.0, 0.99, -0.13),
    9: (0.0, 0.995, 0.09),
    12: (0.0, 0.99, -0.10),
    13: (0.37, 0.92, -0.13),
    14: (-0.37, 0.92, -0.13),
    15: (0.0, 0.97, 0.25),
    16: (0.985, 0.05, -0.17),
    17: (-0.985, 0.05, -0.17),
}
NEUTRAL_DIRECTIONS = {j: np.asarray(v) / np.linalg.norm(v) for j, v in _NEUTRAL.items()}

# Height of the joints above the sole when the foot stands flat (metres): the floor test allows
# for these. The toe ("Foot") joint sits lower than the ankle: the foot bone points down-forward.
ANKLE_SOLE = 0.055
FOOT_PITCH_FLAT = 0.25  # downward angle of the ankle->toe bone when the foot is flat
TOE_SOLE = ANKLE_SOLE - max(T2M.bone_lengths[10], T2M.bone_lengths[11]) * np.sin(FOOT_PITCH_FLAT)
SOLE_OFFSETS = {"ankle": ANKLE_SOLE, "toe": float(TOE_SOLE)}

LEFT, RIGHT = 0, 1
HIP = (1, 2)
KNEE = (4, 5)
ANKLE = (7, 8)
TOE = (10, 11)
SHOULDER = (16, 17)
ELBOW = (18, 19)
WRIST = (20, 21)
SIDE_SIGN = (1.0, -1.0)  # +X is the character's left


def rot_x(a: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) rotations about X."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) rotations about Y (yaw)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) rotations about Z."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def heading_vectors(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T,) yaw -> forward (T, 3) and left (T, 3) horizontal unit vectors."""
    s, c, z = np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)
    return np.stack([s, z, c], -1), np.stack([c, z, -s], -1)


def apply(rotation: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(T, 3, 3) x (T, 3) or (3,) -> (T, 3)."""
    if vectors.ndim == 1:
        return rotation @ vectors
    return np.einsum("tij,tj->ti", rotation, vectors)


def _normalize(v: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def two_bone_ik(root: np.ndarray, target: np.ndarray, upper: float, lower: float, pole: np.ndarray):
    """Analytic two-bone IK.

    root, target, pole: (T, 3) start joint, wanted end position, direction the middle joint
    should bulge towards. Returns (middle (T, 3), end (T, 3), shortfall (T,)), where the bones
    have exactly the given lengths and `shortfall` is how far the end misses an unreachable target.
    """
    offset = target - root
    dist = np.linalg.norm(offset, axis=-1)
    axis = _normalize(offset)
    reach = np.clip(dist, abs(upper - lower) + 1e-6, (upper + lower) * (1.0 - 1e-9))
    cos_a = np.clip((upper**2 + reach**2 - lower**2) / (2.0 * upper * reach), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a**2)
    bend = pole - np.sum(pole * axis, -1, keepdims=True) * axis
    # a pole along the limb gives no bending plane: fall back to any perpendicular
    fallback = np.cross(axis, np.array([1.0, 0.0, 0.0]))
    fallback = np.where(
        np.linalg.norm(fallback, axis=-1, keepdims=True) < 1e-6, np.cross(axis, [0.0, 0.0, 1.0]), fallback
    )
    bend = np.where(np.linalg.norm(bend, axis=-1, keepdims=True) < 1e-6, fallback, bend)
    bend = _normalize(bend)
    middle = root + upper * (cos_a[:, None] * axis + sin_a[:, None] * bend)
    end_goal = root + axis * reach[:, None]
    end = middle + lower * _normalize(end_goal - middle)
    return middle, end, np.maximum(dist - reach, 0.0)


@dataclass
class Pose:
    """Per-frame pose tracks (T frames); see the module docstring for the angle conventions.

    pelvis (T, 3)       global pelvis joint position
    yaw, pitch, roll (T,) pelvis orientation
    spine (T, 3)        total (forward flexion, lateral bend to the right, twist to the left) over
                        the three spine segments
    head (T, 2)         (yaw to the left, pitch down) of the head relative to the chest
    shrug (T, 2)        collar elevation of (left, right)
    wrist (T, 2, 3)     wrist targets of (left, right) relative to the shoulder, in the chest frame
    elbow_pole (T, 2, 3) bulge direction of each elbow, in the chest frame
    ankle (T, 2, 3)     global ankle targets of (left, right)
    foot_yaw (T, 2)     global yaw of each foot (ankle -> toe)
    foot_pitch (T, 2)   downward angle of the ankle -> toe bone (FOOT_PITCH_FLAT when flat)
    knee_pole (T, 2, 3) global bulge direction of each knee
    """

    pelvis: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    spine: np.ndarray
    head: np.ndarray
    shrug: np.ndarray
    wrist: np.ndarray
    elbow_pole: np.ndarray
    ankle: np.ndarray
    foot_yaw: np.ndarray
    foot_pitch: np.ndarray
    knee_pole: np.ndarray

    @property
    def frames(self) -> int:
        return self.pelvis.shape[0]

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        return tuple(cls.__dataclass_fields__)

    @classmethod
    def concatenate(cls, poses: list["Pose"]) -> "Pose":
        return cls(**{f: np.concatenate([getattr(p, f) for p in poses], 0) for f in cls.fields()})


def pelvis_rotation(pose: Pose) -> np.ndarray:
    """(T, 3, 3) global pelvis rotation: yaw, then forward pitch, then roll."""
    return rot_y(pose.yaw) @ rot_x(pose.pitch) @ rot_z(pose.roll)


def hip_positions(pose: Pose, skeleton=T2M) -> np.ndarray:
    """(T, 2, 3) global hip joint positions of (left, right)."""
    r0 = pelvis_rotation(pose)
    lengths = skeleton.bone_lengths
    return np.stack([pose.pelvis + lengths[h] * apply(r0, NEUTRAL_DIRECTIONS[h]) for h in HIP], 1)


def chest_rotation(pose: Pose) -> np.ndarray:
    """(T, 3, 3) rotation of the chest (spine3) segment."""
    r = pelvis_rotation(pose)
    bend = rot_x(pose.spine[:, 0] / 3.0) @ rot_z(pose.spine[:, 1] / 3.0) @ rot_y(pose.spine[:, 2] / 3.0)
    return r @ bend @ bend @ bend


def pose_to_joints(pose: Pose, skeleton=T2M) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics: Pose -> ((T, 22, 3) global t2m joints, (T, 2) leg IK shortfall).

    The shortfall is how far each ankle misses its target (0 when the legs reach)."""
    t = pose.frames
    lengths = skeleton.bone_lengths
    joints = np.zeros((t, 22, 3))
    r_pelvis = pelvis_rotation(pose)
    bend = rot_x(pose.spine[:, 0] / 3.0) @ rot_z(pose.spine[:, 1] / 3.0) @ rot_y(pose.spine[:, 2] / 3.0)
    r_spine1 = r_pelvis @ bend
    r_spine2 = r_spine1 @ bend
    r_chest = r_spine2 @ bend

    def place(j: int, parent: int, rotation: np.ndarray) -> None:
        joints[:, j] = joints[:, parent] + lengths[j] * apply(rotation, NEUTRAL_DIRECTIONS[j])

    joints[:, 0] = pose.pelvis
    place(1, 0, r_pelvis)
    place(2, 0, r_pelvis)
    place(3, 0, r_pelvis)
    place(6, 3, r_spine1)
    place(9, 6, r_spine2)
    place(12, 9, r_chest)
    place(13, 9, r_chest)
    place(14, 9, r_chest)
    r_head = r_chest @ rot_y(pose.head[:, 0]) @ rot_x(pose.head[:, 1])
    place(15, 12, r_head)
    place(16, 13, r_chest @ rot_z(pose.shrug[:, 0]))
    place(17, 14, r_chest @ rot_z(-pose.shrug[:, 1]))

    for side in (LEFT, RIGHT):
        shoulder = joints[:, SHOULDER[side]]
        target = shoulder + apply(r_chest, pose.wrist[:, side])
        pole = apply(r_chest, pose.elbow_pole[:, side])
        elbow, wrist, _ = two_bone_ik(shoulder, target, lengths[ELBOW[side]], lengths[WRIST[side]], pole)
        joints[:, ELBOW[side]] = elbow
        joints[:, WRIST[side]] = wrist

    shortfall = np.zeros((t, 2))
    for side in (LEFT, RIGHT):
        hip = joints[:, HIP[side]]
        knee, ankle, miss = two_bone_ik(
            hip, pose.ankle[:, side], lengths[KNEE[side]], lengths[ANKLE[side]], pose.knee_pole[:, side]
        )
        joints[:, KNEE[side]] = knee
        joints[:, ANKLE[side]] = ankle
        shortfall[:, side] = miss
        yaw, pitch = pose.foot_yaw[:, side], pose.foot_pitch[:, side]
        direction = np.stack([np.sin(yaw) * np.cos(pitch), -np.sin(pitch), np.cos(yaw) * np.cos(pitch)], -1)
        joints[:, TOE[side]] = ankle + lengths[TOE[side]] * direction
    return joints, shortfall


def toe_position(ankle: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, side: int, skeleton=T2M) -> np.ndarray:
    """(T, 3) toe joint for ankle (T, 3) and foot yaw/pitch (T,)."""
    length = skeleton.bone_lengths[TOE[side]]
    direction = np.stack([np.sin(yaw) * np.cos(pitch), -np.sin(pitch), np.cos(yaw) * np.cos(pitch)], -1)
    return ankle + length * direction


def arm_from_angles(flexion, abduction, elbow, hint, side: int, skeleton=T2M):
    """Arm pose from joint angles -> (wrist target (T, 3), elbow pole (T, 3)) in the chest frame.

    flexion: forward raise of the upper arm from hanging (rad); abduction: sideways raise towards
    the arm's own side; elbow: elbow flexion (0 = straight); hint (T, 3) or (3,): the direction the
    forearm bends towards (e.g. forward, or up for a waving forearm). Arrays broadcast to (T,).
    """
    flexion, abduction, elbow = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (flexion, abduction, elbow))
    )
    flexion, abduction, elbow = (np.atleast_1d(x) for x in (flexion, abduction, elbow))
    t = flexion.shape[0]
    down = np.array([0.0, -1.0, 0.0])
    upper = apply(rot_z(SIDE_SIGN[side] * abduction) @ rot_x(-flexion), down)
    hint = np.broadcast_to(np.asarray(hint, dtype=np.float64), (t, 3))
    perp = hint - np.sum(hint * upper, -1, keepdims=True) * upper
    perp = _normalize(perp)
    forearm = np.cos(elbow)[:, None] * upper + np.sin(elbow)[:, None] * perp
    l_up, l_fore = skeleton.bone_lengths[ELBOW[side]], skeleton.bone_lengths[WRIST[side]]
    wrist = l_up * upper + l_fore * forearm
    # the elbow bulges where the upper arm leaves the shoulder-wrist line
    along = _normalize(wrist)
    pole = upper - np.sum(upper * along, -1, keepdims=True) * along
    return wrist, pole
