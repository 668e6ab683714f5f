"""Retargeting maths without Blender: joints -> bone rotations -> joints."""

from pathlib import Path

import numpy as np
import pytest

from backend.motion.synthetic import random_motion
from lamp_blender import armature_math as am
from lamp_blender import retarget as rt
from lamp_blender import skeleton_data

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
CMU = DATA / "cmu_kit14" / "new_joints"
HUMANML3D_CLIP = DATA / "humanml3d_ref" / "new_joints" / "012314.npy"


def random_rotations(rng, n):
    q = am.normalize(rng.normal(size=(n, 4)))
    return am.matrix_from_quaternion(q)


def bone_directions(joints):
    parents = list(skeleton_data.PARENTS[1:])
    return am.normalize(joints[..., 1:, :] - joints[..., parents, :])


def angles_degrees(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def test_axis_conversion_is_a_proper_rotation_and_inverts():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(5, 3))
    z_up = rt.z_up_from_y_up(points)
    np.testing.assert_allclose(z_up[:, 2], points[:, 1])  # HumanML3D's up is Blender's up
    np.testing.assert_allclose(rt.y_up_from_z_up(z_up), points)
    basis = rt.z_up_from_y_up(np.eye(3))
    assert np.isclose(np.linalg.det(basis), 1.0)  # no mirroring: left stays left


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(1)
    matrices = random_rotations(rng, 500)
    q = am.quaternion_from_matrix(matrices)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(am.matrix_from_quaternion(q), matrices, atol=1e-12)
    # near-pi rotations (w ~ 0) take the other branches
    pi_turns = am.matrix_from_quaternion(np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1e-9, 0.6, 0.8, 0]]))
    np.testing.assert_allclose(am.matrix_from_quaternion(am.quaternion_from_matrix(pi_turns)), pi_turns, atol=1e-9)


def test_euler_matches_blender_convention():
    # Blender's 'XYZ' applies X first: R = Rz @ Ry @ Rx; check against the quaternion product
    angles = np.array([0.3, -0.7, 1.1])
    half = angles / 2
    qx = np.array([np.cos(half[0]), np.sin(half[0]), 0, 0])
    qy = np.array([np.cos(half[1]), 0, np.sin(half[1]), 0])
    qz = np.array([np.cos(half[2]), 0, 0, np.sin(half[2])])
    expected = am.matrix_from_quaternion(qz) @ am.matrix_from_quaternion(qy) @ am.matrix_from_quaternion(qx)
    np.testing.assert_allclose(am.matrix_from_euler(angles, "XYZ"), expected, atol=1e-12)
    expected_zyx = am.matrix_from_quaternion(qx) @ am.matrix_from_quaternion(qy) @ am.matrix_from_quaternion(qz)
    np.testing.assert_allclose(am.matrix_from_euler(angles, "ZYX"), expected_zyx, atol=1e-12)


def test_swing_maps_direction_and_is_minimal():
    rng = np.random.default_rng(2)
    a = am.normalize(rng.normal(size=(200, 3)))
    b = am.normalize(rng.normal(size=(200, 3)))
    b[0] = -a[0]  # opposite directions
    b[1] = a[1]  # same direction
    r = rt.swing_matrices(a, b * 3.0)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r, a), b, atol=1e-9)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    axis = am.normalize(np.cross(a[2:], b[2:]))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r[2:], axis), axis, atol=1e-9)  # turns about a x b
    np.testing.assert_allclose(r[1], np.eye(3), atol=1e-12)


def test_kabsch_recovers_rotation_and_never_reflects():
    rng = np.random.default_rng(3)
    truth = random_rotations(rng, 50)
    rest = rng.normal(size=(50, 3, 3))
    current = np.einsum("nij,nkj->nki", truth, rest)
    np.testing.assert_allclose(rt.kabsch_matrices(rest, current), truth, atol=1e-9)
    # a mirrored target still yields a rotation
    mirrored = current * np.array([-1.0, 1.0, 1.0])
    assert np.all(np.linalg.det(rt.kabsch_matrices(rest, mirrored)) > 0)


def _own_rig(offsets=None):
    return rt.smpl_rig_rest(offsets)


MIRROR = np.diag([-1.0, 1.0, 1.0])  # Blender's X-axis mirror
SIDES = [
    (j, skeleton_data.JOINT_NAMES.index("R" + n[1:]))
    for j, n in enumerate(skeleton_data.JOINT_NAMES)
    if n.startswith("L_")
]


@pytest.mark.parametrize("offsets", [None, "schematic"])
def test_own_rig_bones_run_from_each_joint_to_its_child(offsets):
    """Rewritten for the rest pose of issue 38 (it asserted identity rest rotations before): Y along
    the bone, from the joint to its child (the spine's at the pelvis and spine3), leaves on along
    their parent (the toes level), proper rotations."""
    offsets = skeleton_data.rest_offsets() if offsets == "schematic" else None
    rig, bones = _own_rig(offsets)
    heads = rt.smpl_rest_heads(offsets)
    rotations = rig.rest[:, :3, :3]
    np.testing.assert_allclose(
        rotations @ np.swapaxes(rotations, -1, -2), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
    np.testing.assert_allclose(rig.rest[:, :3, 3], heads)
    targets = rt.smpl_bone_targets()
    assert targets[0] == 3 and targets[9] == 12 and targets[12] == 15 and targets[13] == 16 and targets[7] == 10
    for joint, target in enumerate(targets):
        y_axis = rotations[joint, :, 1]
        if target >= 0:
            np.testing.assert_allclose(y_axis, am.normalize(heads[target] - heads[joint]), atol=1e-12)
        else:
            parent = skeleton_data.PARENTS[joint]
            along = am.normalize(heads[joint] - heads[parent])
            if joint in rt.FLAT_LEAVES:
                along = am.normalize(along * np.array([1.0, 1.0, 0.0]))
            np.testing.assert_allclose(y_axis, along, atol=1e-12)


def test_own_rig_rest_is_a_t_pose_of_the_t2m_bone_lengths():
    rig, _ = _own_rig()
    heads = rig.rest[:, :3, 3]
    lengths = np.linalg.norm(heads[1:] - heads[list(skeleton_data.PARENTS[1:])], axis=-1)
    np.testing.assert_allclose(lengths, skeleton_data.BONE_LENGTHS[1:], atol=1e-6)
    names = skeleton_data.JOINT_NAMES
    for side, sign in (("L", 1.0), ("R", -1.0)):  # arms straight out to the side at one height
        arm = heads[[names.index(f"{side}_{n}") for n in ("Shoulder", "Elbow", "Wrist")]]
        np.testing.assert_allclose(am.normalize(np.diff(arm, axis=0)), [[sign, 0, 0]] * 2, atol=1e-12)
    assert heads[names.index("Head"), 2] > heads[names.index("Neck"), 2] + 0.1  # the head above the neck
    ankle, ball = heads[names.index("L_Ankle")], heads[names.index("L_Foot")]
    assert ball[2] == pytest.approx(0.0, abs=1e-6) and 0.03 < ankle[2] < 0.05 and ball[1] < ankle[1] - 0.1


def test_own_rig_rest_frames_mirror_left_and_right():
    """Blender's X-axis mirror (pose mode, Paste Flipped) copies a left bone's rotation onto its right
    twin as (w, x, -y, -z); that is the mirror image only where the twin's rest frame is the left's
    mirrored with its X negated. Bones on the middle keep X to the side, Y and Z in the mirror plane."""
    rig, _ = _own_rig()
    rotations = rig.rest[:, :3, :3]
    for left, right in SIDES:
        np.testing.assert_allclose(rotations[right], MIRROR @ rotations[left] @ MIRROR, atol=1e-12)
    middle = [j for j, n in enumerate(skeleton_data.JOINT_NAMES) if n[:2] not in ("L_", "R_")]
    np.testing.assert_allclose(np.abs(rotations[middle][:, 0, 0]), 1.0, atol=1e-4)
    # local X is the bend axis: knees and elbows bend about it, the feet's X is the legs'
    names = skeleton_data.JOINT_NAMES
    for a, b in (("L_Hip", "L_Knee"), ("L_Knee", "L_Ankle"), ("L_Ankle", "L_Foot"), ("L_Shoulder", "L_Elbow")):
        np.testing.assert_allclose(rotations[names.index(a)][:, 0], rotations[names.index(b)][:, 0], atol=1e-12)
    quaternion = am.normalize(np.array([0.9, 0.2, -0.3, 0.25]))  # any pose of a left bone ...
    flipped = quaternion * np.array([1, 1, -1, -1])  # ... as Paste Flipped puts it on the right one
    for left, right in SIDES:
        world_left = rotations[left] @ am.matrix_from_quaternion(quaternion) @ rotations[left].T
        world_right = rotations[right] @ am.matrix_from_quaternion(flipped) @ rotations[right].T
        np.testing.assert_allclose(world_right, MIRROR @ world_left @ MIRROR, atol=1e-12)


def test_the_earlier_identity_rest_rig_retargets_as_before_and_as_the_new_one():
    """Armatures of earlier versions (every bone +Y, roll 0) keep their rest pose: the retargeting
    reads it, round-trips on it to the same tolerance, and puts their joints where the new rig puts
    its own (the rest orientations only change how the keys are expressed)."""
    from .blender_rigs import legacy_rest_offsets, legacy_smpl_rig_rest

    old, bones = legacy_smpl_rig_rest()
    assert np.all(old.rest[:, :3, :3] == np.eye(3))
    new, _ = _own_rig(legacy_rest_offsets())  # the new layout on the old rest joints
    joints = random_motion("t2m", 60, seed=7, joint_amplitude=0.8)
    old_motion, new_motion = rt.retarget_to_rig(joints, old, bones), rt.retarget_to_rig(joints, new, bones)
    old_back, new_back = rt.joints_from_rig_motion(old, old_motion), rt.joints_from_rig_motion(new, new_motion)
    np.testing.assert_allclose(old_back, new_back, atol=1e-9)
    assert np.abs(old_motion.quaternions - new_motion.quaternions).max() > 0.1  # other keys, same motion
    if HUMANML3D_CLIP.is_file():
        clip = np.load(HUMANML3D_CLIP).astype(np.float64)
        assert np.abs(rt.joints_from_rig_motion(old, rt.retarget_to_rig(clip, old, bones)) - clip).max() < 1e-5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rigid_synthetic_motion_round_trips(seed):
    joints = random_motion("t2m", 80, seed=seed, joint_amplitude=0.8, max_turn=np.pi)
    rig, bones = _own_rig(skeleton_data.rest_offsets())  # the motion's own (schematic) skeleton
    motion = rt.retarget_to_rig(joints, rig, bones)
    assert np.abs(rt.joints_from_rig_motion(rig, motion) - joints).max() < 1e-5


def test_quaternions_are_unit_and_continuous():
    joints = random_motion("t2m", 120, seed=4, joint_amplitude=1.2, max_turn=np.pi)
    rig, bones = _own_rig(skeleton_data.rest_offsets())
    q = rt.retarget_to_rig(joints, rig, bones).quaternions
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    assert np.all(np.sum(q[1:] * q[:-1], axis=-1) >= 0)


def test_real_humanml3d_clip_round_trips_on_default_rig():
    if not HUMANML3D_CLIP.is_file():
        pytest.skip(f"reference data absent: {HUMANML3D_CLIP}")
    joints = np.load(HUMANML3D_CLIP).astype(np.float64)
    rig, bones = _own_rig()
    back = rt.joints_from_rig_motion(rig, rt.retarget_to_rig(joints, rig, bones))
    assert np.abs(back - joints).max() < 1e-5


def test_real_cmu_clips_stay_close_on_default_rig():
    """HumanML3D's processing of CMU subjects keeps each subject's hip spread (the pelvis fan is not
    rigid), so no fixed rig reproduces them exactly; aiming bones at the joints keeps them close."""
    files = sorted(CMU.glob("*.npy")) if CMU.is_dir() else []
    if not files:
        pytest.skip(f"reference data absent: {CMU}")
    rig, bones = _own_rig()
    errors = []
    for path in files:
        joints = np.load(path).astype(np.float64)
        back = rt.joints_from_rig_motion(rig, rt.retarget_to_rig(joints, rig, bones))
        errors.append(np.linalg.norm(back - joints, axis=-1).mean())
        assert errors[-1] < 0.03, path.name
    assert np.mean(errors) < 0.02


def _drifting(joints, seed, stretch=0.03, jitter=0.005):
    """Generated-motion-like damage: smooth per-bone length drift of +-stretch and joint jitter (m)."""
    rng = np.random.default_rng(seed)
    num_frames = joints.shape[0]
    t = np.linspace(0, 2 * np.pi, num_frames)[:, None]
    factors = 1 + stretch * np.sin(t * rng.uniform(0.5, 2, 22) + rng.uniform(0, 2 * np.pi, 22))
    out = joints.copy()
    for joint, parent in enumerate(skeleton_data.PARENTS):
        if parent >= 0:
            bone = joints[:, joint] - joints[:, parent]
            out[:, joint] = out[:, parent] + bone * factors[:, joint, None]
    return out + rng.normal(scale=jitter, size=out.shape)


@pytest.mark.parametrize("seed", [0, 1])
def test_bone_length_drift_stays_under_two_centimetres(seed):
    clean = random_motion("t2m", 120, seed=seed)
    damaged = _drifting(clean, seed)
    rig, bones = _own_rig(skeleton_data.rest_offsets())
    back = rt.joints_from_rig_motion(rig, rt.retarget_to_rig(damaged, rig, bones))
    assert np.linalg.norm(back - damaged, axis=-1).mean() < 0.02
    lengths = np.linalg.norm(back[:, 1:] - back[:, list(skeleton_data.PARENTS[1:])], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(skeleton_data.BONE_LENGTHS[1:], lengths.shape), atol=1e-9)


def _foreign_rig(seed, scale=1.0):
    """A rig with arbitrary rest orientations (random rolls), other proportions, an object transform
    and an extra unmapped bone splitting each thigh: a numpy stand-in for a Mixamo/Rigify armature."""
    rng = np.random.default_rng(seed)
    heads = rt.smpl_rest_heads(skeleton_data.rest_offsets()) * rng.uniform(0.85, 1.2)
    names = list(skeleton_data.JOINT_NAMES)
    parents = list(skeleton_data.PARENTS)
    positions = list(heads)
    for hip, knee in ((1, 4), (2, 5)):
        names.append(f"{names[hip]}_twist")
        parents.append(hip)
        positions.append((heads[hip] + heads[knee]) / 2)
        parents[knee] = len(names) - 1
    rest = np.zeros((len(names), 4, 4))
    rest[:, :3, :3] = random_rotations(rng, len(names))
    rest[:, :3, 3] = positions
    rest[:, 3, 3] = 1
    object_matrix = np.eye(4)
    object_matrix[:3, :3] = am.matrix_from_euler(np.array([0, 0, 0.7])) * scale
    object_matrix[:3, 3] = [1.0, -2.0, 0.0]
    return am.RigRest(tuple(names), tuple(parents), rest, object_matrix), tuple(range(22))


@pytest.mark.parametrize("scale", [1.0, 0.01])
def test_foreign_rig_follows_bone_directions(scale):
    joints = random_motion("t2m", 60, seed=5, joint_amplitude=0.7)
    rig, bones = _foreign_rig(6, scale)
    if scale != 1.0:  # centimetre rig in a 0.01-scaled object: same world size
        rest = rig.rest.copy()
        rest[:, :3, 3] /= scale
        rig = am.RigRest(rig.bone_names, rig.parents, rest, rig.object_matrix)
    ratio = rt.leg_length_ratio(rig, bones)
    motion = rt.retarget_to_rig(joints, rig, bones, root_scale=ratio, aim_at_positions=False)
    back = rt.joints_from_rig_motion(rig, motion)
    assert angles_degrees(bone_directions(back), bone_directions(joints)).max() < 1e-4
    np.testing.assert_allclose(back[:, 0], joints[:, 0] * ratio, atol=1e-9)


def test_wrong_shape_is_a_clear_error():
    rig, bones = _own_rig()
    with pytest.raises(ValueError, match="shape"):
        rt.retarget_to_rig(np.zeros((10, 21, 3)), rig, bones)
