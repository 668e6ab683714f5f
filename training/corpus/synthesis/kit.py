"""Mapping a t2m-skeleton motion onto KIT-ML's 21-joint skeleton (millimetres).

KIT's rest offsets put its "R" joints at +X while its feet point +Z, which no single facing
satisfies (a character facing +Z has its right side at -X). We keep anatomy instead: KIT's R*
joints are placed on the character's real right, its feet point where the character faces, so
HumanML3D's facing computation with KIT's face joints (RH, LH, RS, LS) gives the direction the
character faces and walks. Every KIT joint is its parent plus KIT's bone length along the
direction of the corresponding t2m segment; the legs are re-solved by two-bone IK to the same
planted ankle targets, so bone lengths are KIT's exactly and planted feet stay planted.
"""

from __future__ import annotations

import numpy as np

from backend.motion.skeleton import KIT
from training.corpus.synthesis.kinematics import two_bone_ik

# kit joint -> (kit parent, t2m segment start, t2m segment end) whose direction it takes
_DIRECTION_FROM = {
    1: (0, 0, 3),
    2: (1, 3, 9),
    3: (2, 9, 12),
    4: (3, 12, 15),
    5: (3, 12, 17),
    6: (5, 17, 19),
    7: (6, 19, 21),
    8: (3, 12, 16),
    9: (8, 16, 18),
    10: (9, 18, 20),
    11: (0, 0, 2),
    16: (0, 0, 1),
}
# (kit hip, knee, ankle, mid-foot, toe) and (t2m hip, knee, ankle, toe) per side
_LEGS = {"right": ((11, 12, 13, 14, 15), (2, 5, 8, 11)), "left": ((16, 17, 18, 19, 20), (1, 4, 7, 10))}
LEG_REACH = 0.998


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def kit_from_t2m(t2m: np.ndarray, ankle_targets: np.ndarray, toe_sole: float) -> np.ndarray:
    """t2m joints (T, 22, 3) in metres and their (T, 2, 3) ankle targets (left, right) ->
    KIT joints (T, 21, 3) in millimetres; `toe_sole` (mm) is the toe joint's flat-foot height."""
    scale = 1000.0
    src = t2m * scale
    targets = ankle_targets * scale
    lengths = KIT.bone_lengths
    t = src.shape[0]
    kit = np.zeros((t, 21, 3))
    kit[:, 0] = src[:, 0]
    for j in sorted(_DIRECTION_FROM):
        parent, a, b = _DIRECTION_FROM[j]
        kit[:, j] = kit[:, parent] + lengths[j] * _unit(src[:, b] - src[:, a])
    # lower the whole body where KIT's proportions would leave a planted ankle out of reach
    drop = np.zeros(t)
    for side, ((hip, knee, ankle, _, _), _) in _LEGS.items():
        target = targets[:, 0 if side == "left" else 1]
        reach = LEG_REACH * (lengths[knee] + lengths[ankle])
        offset = kit[:, hip] - target
        horizontal = np.hypot(offset[:, 0], offset[:, 2])
        max_dy = np.sqrt(np.maximum(reach**2 - horizontal**2, 0.0))
        drop = np.maximum(drop, offset[:, 1] - max_dy)
    kit[..., 1] -= drop[:, None]  # the legs are solved afresh below
    for side, ((hip, knee, ankle, mid, toe), (_, t_knee, t_ankle, t_toe)) in _LEGS.items():
        target = targets[:, 0 if side == "left" else 1]
        pole = src[:, t_knee] - 0.5 * (src[:, t_ankle] + kit[:, hip])
        k, a, _ = two_bone_ik(kit[:, hip], target, lengths[knee], lengths[ankle], pole)
        kit[:, knee], kit[:, ankle] = k, a
        foot = _unit(src[:, t_toe] - src[:, t_ankle])
        # KIT's longer foot would dip the toe under the floor where t2m rolls onto its toe:
        # raise the foot's pitch just enough to keep the toe at its flat-foot height
        reach = lengths[mid] + lengths[toe]
        lowest = (toe_sole - a[:, 1]) / reach
        too_low = foot[:, 1] < lowest
        if np.any(too_low):
            horizontal = foot[too_low][:, [0, 2]]
            horizontal /= np.maximum(np.linalg.norm(horizontal, axis=-1, keepdims=True), 1e-9)
            vertical = np.clip(lowest[too_low], -1.0, 1.0)
            foot[too_low] = np.stack(
                [horizontal[:, 0] * np.sqrt(1 - vertical**2), vertical, horizontal[:, 1] * np.sqrt(1 - vertical**2)], -1
            )
        kit[:, mid] = a + lengths[mid] * foot
        kit[:, toe] = kit[:, mid] + lengths[toe] * foot
    return kit
