"""HumanML3D's motion representation, both ways.

`features_from_joints` follows HumanML3D's `motion_representation` processing step by step:

1. Retarget ("uniform skeleton"): inverse kinematics of the input, then forward kinematics with the
   skeleton's target bone lengths; the root trajectory is scaled by the ratio of the target's to the
   clip's leg length (two bones, `Skeleton.scale_bones`, measured on the first frame).
2. Floor: subtract the lowest Y of any joint in any frame.
3. Origin: subtract the first frame's root X and Z.
4. Face +Z: one Y rotation for the whole clip, from the first frame's face joints
   (right hip - left hip + right shoulder - left shoulder, crossed with +Y).
   The result is what this module calls the *processing frame* (HumanML3D's `global_positions`).
5. Foot contacts: squared displacement of ankle and toe between frames below the skeleton's threshold.
6. Root rotation per frame: inverse kinematics with the forward direction Gaussian-smoothed over time
   (sigma 20 frames, `nearest` edges). HumanML3D's IK unpacks the face joints as (l_hip, r_hip, ...),
   so its across vector is (left hip - right hip) + (right shoulder - left shoulder); we keep that
   quirk, it is in every HumanML3D file.
7. Features per frame t < T-1: [0] arcsin of the Y component of r[t+1] r[t]^-1 (a half angle),
   [1:3] X, Z of the root displacement t -> t+1 rotated by r[t+1], [3] root height, then the
   root-relative positions rotated by r[t] (joints 1..J-1), the continuous 6D local rotations of the
   IK (joints 1..J-1), the displacement t -> t+1 of every joint rotated by r[t], and the foot contacts
   (left ankle, left toe, right ankle, right toe).

`joints_from_features` is HumanML3D's `recover_from_ric`: integrate the root's Y rotation (cumulative
sum of the half-angle velocities of the earlier frames) and its XZ velocity, then rotate the
root-relative positions back and add the root.

Two HumanML3D properties we reproduce rather than fix, because every HumanML3D file has them:
- its IK sets the first frame's root rotation to the identity (the raw step-4 facing), while later
  frames use the smoothed facing; so feature frame 0's rotation velocity jumps from the raw to the
  smoothed facing, and recovery starts exactly in the processing frame: `canonicalize_joints`.

One HumanML3D property we fix by default: its root quaternions all have w >= 0, so when the smoothed
facing passes through -Z (a turn past 180 degrees from the start: circles, about-turns) the
frame-to-frame quaternion changes sign and the arcsin in [0] gets the wrong sign for that one frame;
recovery then carries a heading error of twice that frame's turn from there on. We take the
frame-to-frame rotation in the w >= 0 hemisphere (the same rotation, so every clip that never crosses
-Z is unchanged, bit for bit) and recovery stays exact. `humanml3d_turn_quirk=True` reproduces the
official behaviour, for comparing with files that contain it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from backend.motion import quaternion as quat
from backend.motion.skeleton import Skeleton, get_skeleton

# HumanML3D smooths the IK forward direction with this sigma (frames), for every skeleton.
FORWARD_SMOOTHING_SIGMA = 20.0


@dataclass(frozen=True)
class FeatureLayout:
    """Where each block of the feature vector lives, for a skeleton with J joints."""

    num_joints: int

    @property
    def root_rot_velocity(self) -> slice:
        return slice(0, 1)

    @property
    def root_linear_velocity(self) -> slice:
        return slice(1, 3)

    @property
    def root_height(self) -> slice:
        return slice(3, 4)

    @property
    def root(self) -> slice:
        return slice(0, 4)

    @property
    def positions(self) -> slice:
        return slice(4, 4 + (self.num_joints - 1) * 3)

    @property
    def rotations(self) -> slice:
        start = self.positions.stop
        return slice(start, start + (self.num_joints - 1) * 6)

    @property
    def velocities(self) -> slice:
        start = self.rotations.stop
        return slice(start, start + self.num_joints * 3)

    @property
    def foot_contacts(self) -> slice:
        start = self.velocities.stop
        return slice(start, start + 4)

    @property
    def dim(self) -> int:
        return self.foot_contacts.stop

    def blocks(self) -> tuple[slice, ...]:
        """The blocks HumanML3D averages the std over, in order."""
        return (
            self.root_rot_velocity,
            self.root_linear_velocity,
            self.root_height,
            self.positions,
            self.rotations,
            self.velocities,
            self.foot_contacts,
        )


def feature_layout(skeleton: str | Skeleton = "t2m") -> FeatureLayout:
    return FeatureLayout(get_skeleton(skeleton).num_joints)


# ----------------------------------------------------------------------------------------------
# validation


def validate_joints(joints: np.ndarray, skel: Skeleton, min_frames: int, name: str = "joints") -> np.ndarray:
    """joints (T, J, 3) as float64, or a ValueError naming `name` (e.g. a file) and the problem."""
    joints = np.asarray(joints)
    if joints.ndim != 3 or joints.shape[1:] != (skel.num_joints, 3):
        raise ValueError(
            f"{name} must have shape (T, {skel.num_joints}, 3) for skeleton {skel.name!r}, got {joints.shape}"
        )
    if joints.shape[0] < min_frames:
        raise ValueError(f"{name} needs at least {min_frames} frames, got {joints.shape[0]}")
    if not np.issubdtype(joints.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {joints.dtype}")
    joints = joints.astype(np.float64)
    if not np.all(np.isfinite(joints)):
        bad = np.argwhere(~np.isfinite(joints))[0]
        raise ValueError(f"{name} contains NaN or inf (first at frame {bad[0]}, joint {bad[1]})")
    return joints


def validate_features(features: np.ndarray, skel: Skeleton, name: str = "features") -> np.ndarray:
    """features (..., T, D) as float64, or a ValueError naming `name` (e.g. a file) and the problem."""
    features = np.asarray(features)
    dim = skel.feature_dim
    if features.ndim < 2 or features.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., T, {dim}) for skeleton {skel.name!r}, got {features.shape}")
    if features.shape[-2] < 1:
        raise ValueError(f"{name} has no frames")
    if not np.issubdtype(features.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {features.dtype}")
    features = features.astype(np.float64)
    if not np.all(np.isfinite(features)):
        bad = np.argwhere(~np.isfinite(features))[0]
        raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return features


# ----------------------------------------------------------------------------------------------
# kinematics in HumanML3D's convention: the quaternion stored at joint c rotates the bone that
# ends at c; each kinematic chain starts from the root rotation (not from its first joint's).


def bone_lengths(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(..., J) length of the bone ending at each joint (root: 0) of joints (..., J, 3)."""
    skel = get_skeleton(skeleton)
    joints = np.asarray(joints, dtype=np.float64)
    parents = np.asarray(skel.parents)
    lengths = np.zeros(joints.shape[:-1])
    lengths[..., 1:] = np.linalg.norm(joints[..., 1:, :] - joints[..., parents[1:], :], axis=-1)
    return lengths


def facing_rotation(joints: np.ndarray, skeleton: str | Skeleton = "t2m", smooth: bool = True) -> np.ndarray:
    """(T, 4) HumanML3D's root rotation per frame: the Y rotation taking its forward direction to +Z.

    joints: (T, J, 3). The forward direction is +Y x ((left hip - right hip) + (right shoulder -
    left shoulder)), as HumanML3D's inverse kinematics computes it, optionally Gaussian-smoothed.
    """
    skel = get_skeleton(skeleton)
    r_hip, l_hip, r_shoulder, l_shoulder = skel.face_joints
    # HumanML3D's IK reads the face joints as (l_hip, r_hip, ...): the hip term is reversed.
    across = (joints[:, l_hip] - joints[:, r_hip]) + (joints[:, r_shoulder] - joints[:, l_shoulder])
    across = across / np.linalg.norm(across, axis=-1, keepdims=True)
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)
    if smooth:
        forward = gaussian_filter1d(forward, FORWARD_SMOOTHING_SIGMA, axis=0, mode="nearest")
    forward = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    return quat.qbetween(forward, np.array([0.0, 0.0, 1.0]))


def inverse_kinematics(
    joints: np.ndarray, skeleton: str | Skeleton = "t2m", smooth_forward: bool = False
) -> np.ndarray:
    """(T, J, 4) HumanML3D's local joint rotations of joints (T, J, 3).

    [:, 0] is the root (facing) rotation; [:, c] for c > 0 is the rotation of the bone ending at c
    relative to the rotation it inherits in its kinematic chain. Each bone's global rotation is the
    shortest arc from its rest direction to its current direction (no twist is observable).
    """
    skel = get_skeleton(skeleton)
    directions = np.asarray(skel.offset_directions, dtype=np.float64)
    root = facing_rotation(joints, skel, smooth=smooth_forward)
    # HumanML3D's IK (the version its data was made with) pins the first frame's root to identity.
    root[0] = quat.identity()
    parents, children, inherits = _chain_links(skel)
    # Every bone's global rotation at once; a bone's local rotation is relative to the global rotation
    # of the bone before it in its chain, or to the root for a chain's first bone (as HumanML3D's loop,
    # whose running product of local rotations is that global rotation).
    bones = joints[:, children] - joints[:, parents]
    global_rotations = quat.qbetween(np.broadcast_to(directions[children], bones.shape), bones)
    frames = np.concatenate([root[:, None], global_rotations], axis=1)  # index 0: the root, i + 1: link i
    local = np.zeros(joints.shape[:-1] + (4,))
    local[:, 0] = root
    local[:, children] = quat.qmul(quat.qinv(frames[:, inherits]), global_rotations)
    return local


def _chain_links(skel: Skeleton) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(parents, children, inherits) of every bone of the kinematic chains, in chain order: `inherits[i]`
    is 0 for a chain's first bone (its local rotation is relative to the root's) and otherwise 1 + the
    index of the bone before it in its chain."""
    parents, children, inherits = [], [], []
    for chain in skel.kinematic_chains:
        for k, (parent, child) in enumerate(zip(chain[:-1], chain[1:])):
            inherits.append(0 if k == 0 else len(children))  # the previous link's index + 1
            parents.append(parent)
            children.append(child)
    return np.array(parents), np.array(children), np.array(inherits)


def forward_kinematics(
    local_rotations: np.ndarray,
    root_positions: np.ndarray,
    skeleton: str | Skeleton = "t2m",
    bone_lengths: np.ndarray | None = None,
) -> np.ndarray:
    """(..., J, 3) joints from HumanML3D-convention local rotations (..., J, 4) and root (..., 3).

    bone_lengths: (J,) lengths of the bones ending at each joint; the skeleton's target lengths by
    default.
    """
    skel = get_skeleton(skeleton)
    lengths = np.asarray(skel.bone_lengths if bone_lengths is None else bone_lengths, dtype=np.float64)
    offsets = np.asarray(skel.offset_directions, dtype=np.float64) * lengths[:, None]
    local_rotations = np.asarray(local_rotations, dtype=np.float64)
    parents, children, inherits = _chain_links(skel)
    # the rotations accumulate along each chain; then every bone is rotated at once and placed from
    # its parent, in chain order (a chain starts at a joint an earlier chain has placed)
    rotations = np.empty(local_rotations.shape[:-2] + (len(children), 4))
    for link, child in enumerate(children):
        base = local_rotations[..., 0, :] if inherits[link] == 0 else rotations[..., inherits[link] - 1, :]
        rotations[..., link, :] = quat.qmul(base, local_rotations[..., child, :])
    bones = quat.qrot(rotations, offsets[children])
    joints = np.zeros(local_rotations.shape[:-1] + (3,))
    joints[..., 0, :] = root_positions
    for link, (parent, child) in enumerate(zip(parents, children)):
        joints[..., child, :] = bones[..., link, :] + joints[..., parent, :]
    return joints


def uniform_skeleton(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T, J, 3) joints retargeted onto the skeleton's target bone lengths (HumanML3D step 1)."""
    skel = get_skeleton(skeleton)
    joints = validate_joints(joints, skel, min_frames=1)
    if skel.scale_bones is None:
        raise ValueError(f"skeleton {skel.name!r} defines no scale_bones for retargeting")
    source_lengths = bone_lengths(joints[0], skel)
    target_lengths = np.asarray(skel.bone_lengths, dtype=np.float64)
    b1, b2 = skel.scale_bones
    source_leg = source_lengths[b1] + source_lengths[b2]
    if source_leg <= 0:
        raise ValueError("joints: the first frame's leg bones have zero length; cannot retarget")
    scale = (target_lengths[b1] + target_lengths[b2]) / source_leg
    rotations = inverse_kinematics(joints, skel, smooth_forward=False)
    return forward_kinematics(rotations, joints[:, 0] * scale, skel)


# ----------------------------------------------------------------------------------------------
# processing


@dataclass(frozen=True)
class ProcessedMotion:
    """Intermediate results of HumanML3D's processing of one clip of T frames."""

    positions: np.ndarray  # (T, J, 3) processing frame: retargeted, floored, origin, raw facing +Z
    root_rotation: np.ndarray  # (T, 4) smoothed-facing root rotation r[t]
    local_rotations: np.ndarray  # (T, J, 4) IK rotations with the smoothed root
    features: np.ndarray  # (T-1, D)

    @property
    def canonical(self) -> np.ndarray:
        """(T, J, 3) the joints recovery reproduces: the processing frame itself, since r[0] is the identity."""
        return self.positions


def to_processing_frame(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T, J, 3) HumanML3D steps 1-4: retargeted, on the floor, first root XZ at 0, facing +Z."""
    skel = get_skeleton(skeleton)
    positions = uniform_skeleton(joints, skel)
    positions[..., 1] -= positions[..., 1].min()
    first = positions[0]
    positions = positions - first[0] * np.array([1.0, 0.0, 1.0])
    r_hip, l_hip, r_shoulder, l_shoulder = skel.face_joints
    across = (first[r_hip] - first[l_hip]) + (first[r_shoulder] - first[l_shoulder])
    across = across / np.linalg.norm(across)
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError("joints: the first frame's hips and shoulders give no horizontal facing direction")
    rotation = quat.qbetween(forward / norm, np.array([0.0, 0.0, 1.0]))
    return quat.qrot(rotation, positions)


def foot_contacts(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T-1, 4) HumanML3D foot contacts of joints (T, J, 3): left ankle, left toe, right ankle, right toe.

    A joint is in contact between frames t and t+1 when its squared displacement is below the
    skeleton's threshold (in its unit squared). `features_from_joints` applies this after
    retargeting; this function applies it to the joints as given.
    """
    skel = get_skeleton(skeleton)
    joints = validate_joints(joints, skel, min_frames=2)
    feet = list(skel.left_foot) + list(skel.right_foot)
    squared = np.sum((joints[1:, feet] - joints[:-1, feet]) ** 2, axis=-1)
    return (squared < skel.contact_threshold).astype(np.float64)


def process_joints(
    joints: np.ndarray, skeleton: str | Skeleton = "t2m", humanml3d_turn_quirk: bool = False
) -> ProcessedMotion:
    """All of HumanML3D's processing of global joints (T, J, 3) (Y-up, skeleton units), T >= 2."""
    skel = get_skeleton(skeleton)
    joints = validate_joints(joints, skel, min_frames=2)
    positions = to_processing_frame(joints, skel)
    contacts = foot_contacts(positions, skel)

    local_rotations = inverse_kinematics(positions, skel, smooth_forward=True)
    r_rot = local_rotations[:, 0]
    root_velocity = quat.qrot(r_rot[1:], positions[1:, 0] - positions[:-1, 0])
    r_velocity = quat.qmul(r_rot[1:], quat.qinv(r_rot[:-1]))
    if not humanml3d_turn_quirk:
        r_velocity = r_velocity * np.where(r_velocity[:, :1] < 0, -1.0, 1.0)
    rot_velocity = np.arcsin(np.clip(r_velocity[:, 2:3], -1.0, 1.0))

    relative = positions.copy()
    relative[..., 0] -= positions[:, 0:1, 0]
    relative[..., 2] -= positions[:, 0:1, 2]
    relative = quat.qrot(r_rot[:, None], relative)

    num = len(positions) - 1
    cont6d = quat.quaternion_to_cont6d(local_rotations[:, 1:])
    local_velocity = quat.qrot(r_rot[:-1, None], positions[1:] - positions[:-1])
    features = np.concatenate(
        [
            rot_velocity,
            root_velocity[:, [0, 2]],
            relative[:-1, 0, 1:2],
            relative[:-1, 1:].reshape(num, -1),
            cont6d[:-1].reshape(num, -1),
            local_velocity.reshape(num, -1),
            contacts,
        ],
        axis=-1,
    )
    return ProcessedMotion(positions=positions, root_rotation=r_rot, local_rotations=local_rotations, features=features)


def features_from_joints(
    joints: np.ndarray, skeleton: str | Skeleton = "t2m", humanml3d_turn_quirk: bool = False
) -> np.ndarray:
    """(T-1, D) HumanML3D features of global joint positions (T, J, 3), Y-up, in the skeleton's unit.

    D is 263 for t2m (22 joints) and 251 for kit (21 joints). See the module docstring for
    `humanml3d_turn_quirk`.
    """
    return process_joints(joints, skeleton, humanml3d_turn_quirk).features


def canonicalize_joints(joints: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T, J, 3) the joints HumanML3D's features describe, in the frame recovery returns them in.

    Retargeted, floored, first root XZ at the origin, the first frame's face joints facing +Z.
    `joints_from_features(features_from_joints(j))` equals its first T-1 frames (unless
    the clip turns past 180 degrees from its initial facing; see the module docstring).
    """
    return process_joints(joints, skeleton).canonical


# ----------------------------------------------------------------------------------------------
# recovery


def recover_root(features: np.ndarray, skeleton: str | Skeleton = "t2m") -> tuple[np.ndarray, np.ndarray]:
    """Root rotations (..., T, 4) and root positions (..., T, 3) from features (..., T, D).

    The rotation of frame t is about +Y by twice the sum of the half-angle velocities of frames < t;
    the XZ position integrates the root velocities of frames < t rotated back by the rotation of the
    frame they end in; Y is the feature's root height.
    """
    skel = get_skeleton(skeleton)
    features = validate_features(features, skel)
    return _recover_root(features)


def _recover_root(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    half_angle = np.zeros(features.shape[:-1])
    half_angle[..., 1:] = features[..., :-1, 0]
    half_angle = np.cumsum(half_angle, axis=-1)
    rotation = np.zeros(features.shape[:-1] + (4,))
    rotation[..., 0] = np.cos(half_angle)
    rotation[..., 2] = np.sin(half_angle)

    steps = np.zeros(features.shape[:-1] + (3,))
    steps[..., 1:, 0] = features[..., :-1, 1]
    steps[..., 1:, 2] = features[..., :-1, 2]
    position = np.cumsum(quat.qrot(quat.qinv(rotation), steps), axis=-2)
    position[..., 1] = features[..., 3]
    return rotation, position


def joints_from_features(features: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(..., T, J, 3) joint positions recovered from features (..., T, D) (HumanML3D `recover_from_ric`).

    Works on any leading batch dimensions; T is the feature length.
    """
    skel = get_skeleton(skeleton)
    features = validate_features(features, skel)
    rotation, root = _recover_root(features)
    layout = FeatureLayout(skel.num_joints)
    relative = features[..., layout.positions].reshape(features.shape[:-1] + (skel.num_joints - 1, 3))
    positions = quat.qrot(quat.qinv(rotation)[..., None, :], relative)
    positions[..., 0] += root[..., None, 0]
    positions[..., 2] += root[..., None, 2]
    return np.concatenate([root[..., None, :], positions], axis=-2)


def joints_from_features_batch(features: list[np.ndarray], skeleton: str | Skeleton = "t2m") -> list[np.ndarray]:
    """Recovery of clips of different lengths: a list of (T_i, D) -> a list of (T_i, J, 3)."""
    return [joints_from_features(f, skeleton) for f in features]


def extrapolate_last_frame(features: np.ndarray, skeleton: str | Skeleton = "t2m") -> np.ndarray:
    """(T+1, J, 3) the T recovered frames plus the frame after the last, from its local velocities.

    HumanML3D features of T frames describe T+1 joint frames: the last one is the last frame
    moved by its joint velocities (rotated back by the last root rotation).
    """
    skel = get_skeleton(skeleton)
    features = validate_features(features, skel)
    if features.ndim != 2:
        raise ValueError(f"features must have shape (T, {skel.feature_dim}), got {features.shape}")
    joints = joints_from_features(features, skel)
    rotation, _ = _recover_root(features)
    layout = FeatureLayout(skel.num_joints)
    velocity = features[-1, layout.velocities].reshape(skel.num_joints, 3)
    last = joints[-1] + quat.qrot(quat.qinv(rotation[-1]), velocity)
    return np.concatenate([joints, last[None]], axis=0)
