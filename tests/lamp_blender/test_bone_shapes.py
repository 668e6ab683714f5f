"""The stick-figure shape geometry (numpy): lines reach the children, end sticks follow the limb, and a
bone's rest rotation is undone so the shape lands in armature space as drawn."""

import numpy as np

from lamp_blender import retarget, skeleton_data
from lamp_blender.bone_shapes import END_STICK_M, JOINT_MARKER_M, stick_ends, stick_shape


def _rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_every_joint_reaches_its_children_and_end_joints_carry_on_along_the_limb():
    heads = retarget.smpl_rest_heads()
    children = retarget.children_of(skeleton_data.PARENTS)
    for joint in range(skeleton_data.NUM_JOINTS):
        ends = stick_ends(heads, skeleton_data.PARENTS, joint)
        if children[joint]:
            np.testing.assert_allclose(heads[joint] + ends, heads[children[joint]], atol=1e-12)
        else:
            limb = heads[joint] - heads[skeleton_data.PARENTS[joint]]
            assert ends.shape == (1, 3) and np.isclose(np.linalg.norm(ends[0]), END_STICK_M)
            assert np.dot(ends[0], limb) / (np.linalg.norm(ends[0]) * np.linalg.norm(limb)) > 1 - 1e-9
    leaves = [skeleton_data.JOINT_NAMES[j] for j in range(skeleton_data.NUM_JOINTS) if not children[j]]
    assert sorted(leaves) == ["Head", "L_Foot", "L_Wrist", "R_Foot", "R_Wrist"]


def test_shape_vertices_are_in_bone_space_and_edges_are_valid():
    heads = retarget.smpl_rest_heads()
    pelvis_children = 3
    rotation = _rotation(1)
    vertices, edges = stick_shape(heads, skeleton_data.PARENTS, 0, rotation)
    assert vertices.shape == (1 + pelvis_children + 6, 3) and len(edges) == pelvis_children + 12
    assert all(0 <= a < len(vertices) and 0 <= b < len(vertices) and a != b for a, b in edges)
    in_armature = vertices @ rotation.T  # what Blender draws: rest rotation @ bone-space vertex
    np.testing.assert_allclose(in_armature[1:4], heads[[1, 2, 3]] - heads[0], atol=1e-12)
    marker = np.linalg.norm(in_armature[4:], axis=1)
    np.testing.assert_allclose(marker, JOINT_MARKER_M)
    identity, _ = stick_shape(heads, skeleton_data.PARENTS, 0)
    np.testing.assert_allclose(identity[1:4], heads[[1, 2, 3]] - heads[0], atol=1e-12)


def test_the_rigs_own_rest_rotations_put_the_lines_on_the_children():
    rig, _ = retarget.smpl_rig_rest()
    heads = rig.rest[:, :3, 3]
    children = retarget.children_of(skeleton_data.PARENTS)
    for joint in range(skeleton_data.NUM_JOINTS):
        rotation = rig.rest[joint, :3, :3]
        vertices, _ = stick_shape(heads, skeleton_data.PARENTS, joint, rotation)
        drawn = vertices @ rotation.T + heads[joint]  # Bone.matrix_local applied to the shape
        if children[joint]:
            np.testing.assert_allclose(drawn[1 : 1 + len(children[joint])], heads[children[joint]], atol=1e-12)
