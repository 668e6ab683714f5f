"""Fitting generated joints onto a rigid skeleton (t2m), frame by frame.

The model generates joint positions whose bone lengths vary from frame to frame (a forearm's length
has a std of about 15% of its mean), which a rig cannot show: a rig's bones are rigid. The fit walks
every kinematic chain out from the pelvis; each bone keeps the direction the generated joints give it
and takes the skeleton's length. Walking alone would move the hands and feet by the sum of every
length error above them, and contacts (a planted foot, a hand on a table) would slide; so for the
arms and legs the end effector (wrist, ankle) stays where the model put it whenever the limb can reach
it: the two-bone chain (shoulder-elbow-wrist, hip-knee-ankle) is solved analytically, with the
generated elbow / knee as the pole that picks the bend plane. Beyond the effector the toe continues
with its own generated direction.

Joints are (T, 22, 3) in HumanML3D's t2m order, metres, Y up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backend.motion.features import bone_lengths as measure_bone_lengths
from backend.motion.features import validate_joints
from backend.motion.skeleton import T2M

# limb root -> (middle joint, end effector): left leg, right leg, left arm, right arm
LIMBS: dict[int, tuple[int, int]] = {1: (4, 7), 2: (5, 8), 16: (18, 20), 17: (19, 21)}
HANDS = (20, 21)
FEET = (7, 8, 10, 11)
_UP = np.array([0.0, 1.0, 0.0])
# Below this length (metres) a vector has no usable direction; every such case takes a fallback.
_TINY = 1e-9


@dataclass(frozen=True)
class FitResult:
    joints: np.ndarray  # (T, 22, 3) fitted joints (kept frames exactly as given)
    displacement: np.ndarray  # (T, 22) metres each joint moved in the fit (0 on kept frames)
    unreachable: np.ndarray  # (T, 4) bool: the effector was out of reach (L leg, R leg, L arm, R arm)
    hand_median: float  # displacement of the wrists (20, 21) over the fitted frames, metres
    hand_p95: float
    foot_median: float  # displacement of ankles and toes (7, 8, 10, 11) over the fitted frames
    foot_p95: float

    def summary(self) -> dict[str, float]:
        return {
            "hand_median": self.hand_median,
            "hand_p95": self.hand_p95,
            "foot_median": self.foot_median,
            "foot_p95": self.foot_p95,
            "unreachable_fraction": float(self.unreachable.mean()) if self.unreachable.size else 0.0,
        }


def unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(..., 3) v normalised; where v has (almost) no length, the unit `fallback` (broadcast)."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    fallback = np.broadcast_to(fallback, v.shape)
    return np.where(norm > _TINY, v / np.maximum(norm, _TINY), fallback)


def any_perpendicular(v: np.ndarray) -> np.ndarray:
    """(..., 3) a unit vector perpendicular to v (any one; v of zero length gives +X)."""
    # the axis of v's smallest component is never parallel to v
    helper = np.eye(3)[np.argmin(np.abs(v), axis=-1)]
    return unit(np.cross(v, helper), np.array([1.0, 0.0, 0.0]))


def body_forward(joints: np.ndarray) -> np.ndarray:
    """(T, 3) the horizontal direction the hips face: +Y x (right hip - left hip) (+Z at rest)."""
    forward = np.cross(_UP, joints[:, 2] - joints[:, 1])
    forward[:, 1] = 0.0
    return unit(forward, np.array([0.0, 0.0, 1.0]))


def bend_direction(root: np.ndarray, middle: np.ndarray, end: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """(..., 3) unit direction the middle joint (knee, elbow) sticks out of the root-end line; the
    unit `hint` (...) where the limb is straight."""
    axis = unit(end - root, unit(middle - root, hint))
    off = middle - root
    return unit(off - np.sum(off * axis, axis=-1, keepdims=True) * axis, hint)


def two_bone_ik(
    root: np.ndarray, target: np.ndarray, pole: np.ndarray, upper: float, lower: float, hint: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Analytic two-bone IK: (middle joint, end joint, reached), each over the leading dims.

    root, target, pole: (..., 3); upper, lower: the two bone lengths. The end lands on the target
    when |target - root| lies in [|upper - lower|, upper + lower] (`reached`), else on the line from
    the root toward the target at the nearest reachable distance (full reach when too far). The
    middle joint bends toward the pole (the side of the root-target line the pole is on); `hint`
    (..., 3) is the bend direction used when the pole lies on that line (a straight limb).
    """
    v = target - root
    distance = np.linalg.norm(v, axis=-1)
    # a target on the root has no direction: aim through the pole instead, then the hint
    axis = unit(v, unit(pole - root, hint))
    longest, shortest = upper + lower, abs(upper - lower)
    reached = (distance <= longest * (1 + 1e-12)) & (distance >= shortest * (1 - 1e-12))
    reach = np.clip(distance, shortest, longest)
    # keep the exact target when it is reachable (no round trip through normalise-and-scale)
    end = np.where(reached[..., None], target, root + axis * reach[..., None])
    # law of cosines: the angle at the root between the root-end line and the upper bone
    cos_root = np.divide(
        upper**2 + reach**2 - lower**2, 2 * upper * reach, out=np.zeros_like(reach), where=reach > _TINY
    )
    cos_root = np.clip(cos_root, -1.0, 1.0)
    sin_root = np.sqrt(1.0 - cos_root**2)

    def off_axis(p: np.ndarray) -> np.ndarray:
        return p - np.sum(p * axis, axis=-1, keepdims=True) * axis

    bend = unit(off_axis(pole - root), unit(off_axis(hint), any_perpendicular(axis)))
    middle = root + upper * (cos_root[..., None] * axis + sin_root[..., None] * bend)
    return middle, end, reached


def _summary(displacement: np.ndarray, joints: tuple[int, ...]) -> tuple[float, float]:
    values = displacement[:, list(joints)].ravel()
    if values.size == 0:
        return 0.0, 0.0
    return float(np.median(values)), float(np.percentile(values, 95))


def fit_to_skeleton(
    joints: np.ndarray, bone_lengths: np.ndarray | None = None, keep_frames: np.ndarray | None = None
) -> FitResult:
    """Fit every frame of joints (T, 22, 3) onto a rigid t2m skeleton (see the module docstring).

    bone_lengths: (22,) the length of the bone ending at each joint (the root's is ignored); the t2m
    target skeleton's by default. keep_frames: (T,) bool, frames returned exactly as given (a user's
    kept frames when in-painting); they are not fitted.
    """
    skel = T2M
    given = validate_joints(joints, skel, min_frames=1)
    num_frames = len(given)
    lengths = np.asarray(skel.bone_lengths if bone_lengths is None else bone_lengths, dtype=np.float64)
    if lengths.shape != (skel.num_joints,) or not np.all(np.isfinite(lengths)) or np.any(lengths[1:] <= 0):
        raise ValueError(f"bone_lengths must be {skel.num_joints} finite lengths, positive past the root")
    keep = np.zeros(num_frames, bool) if keep_frames is None else np.asarray(keep_frames)
    if keep.shape != (num_frames,) or keep.dtype != bool:
        raise ValueError(f"keep_frames must be a boolean array of shape ({num_frames},), got {keep.dtype} {keep.shape}")

    rest_directions = np.asarray(skel.offset_directions, dtype=np.float64)
    forward = body_forward(given)
    # knees bend forward, elbows backward: the bend used where a generated limb is dead straight
    hints = {1: forward, 2: forward, 16: -forward, 17: -forward}
    fitted = np.zeros_like(given)
    fitted[:, 0] = given[:, 0]  # the pelvis is where the model put it; everything hangs from it
    unreachable = np.zeros((num_frames, len(LIMBS)), bool)
    for chain in skel.kinematic_chains:  # each chain's first joint is placed by an earlier chain
        i = 1
        while i < len(chain):
            parent, child = chain[i - 1], chain[i]
            if parent in LIMBS and LIMBS[parent][0] == child:
                middle, end = LIMBS[parent]
                fitted[:, middle], fitted[:, end], reached = two_bone_ik(
                    fitted[:, parent], given[:, end], given[:, middle], lengths[middle], lengths[end], hints[parent]
                )
                unreachable[:, list(LIMBS).index(parent)] = ~reached
                i += 2
                continue
            # a zero-length generated bone has no direction: the rest pose's (unrotated) instead
            direction = unit(given[:, child] - given[:, parent], rest_directions[child])
            fitted[:, child] = fitted[:, parent] + lengths[child] * direction
            i += 1

    fitted[keep] = given[keep]
    unreachable[keep] = False
    displacement = np.linalg.norm(fitted - given, axis=-1)
    hand = _summary(displacement[~keep], HANDS)
    foot = _summary(displacement[~keep], FEET)
    return FitResult(
        joints=fitted,
        displacement=displacement,
        unreachable=unreachable,
        hand_median=hand[0],
        hand_p95=hand[1],
        foot_median=foot[0],
        foot_p95=foot[1],
    )


def bone_length_spread(joints: np.ndarray) -> np.ndarray:
    """(22,) std over frames of each bone's length divided by its mean (root: 0), for reports."""
    lengths = measure_bone_lengths(np.asarray(joints, dtype=np.float64), T2M)
    mean = lengths.mean(axis=0)
    return np.divide(lengths.std(axis=0), mean, out=np.zeros_like(mean), where=mean > 0)
