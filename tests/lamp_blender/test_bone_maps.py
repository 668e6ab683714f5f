"""Resolving which bone of a rig sits at each t2m joint."""

import pytest

from lamp_blender import bone_maps, skeleton_data


def test_lamp_rig_names_are_the_smpl_joint_names():
    found = bone_maps.resolve_bone_map(skeleton_data.JOINT_NAMES)
    assert found.scheme == "smpl" and found.bones == skeleton_data.JOINT_NAMES


@pytest.mark.parametrize("namespace", ["mixamorig:", "mixamorig1:", "Character:", ""])
def test_mixamo_names_with_any_namespace(namespace):
    names = [namespace + n for n in bone_maps.MIXAMO] + [namespace + "HeadTop_End", namespace + "LeftHandIndex1"]
    found = bone_maps.resolve_bone_map(reversed(names))
    assert found.scheme == "mixamo"
    assert found.bones[0] == namespace + "Hips" and found.bones[20] == namespace + "LeftHand"


def test_rigify_prefers_deform_bones_over_org_and_metarig():
    metarig = list(bone_maps.RIGIFY)
    generated = ["DEF-" + n for n in metarig] + ["ORG-" + n for n in metarig] + ["root", "MCH-torso"]
    assert bone_maps.resolve_bone_map(generated).scheme == "rigify-DEF"
    assert bone_maps.resolve_bone_map(["ORG-" + n for n in metarig]).bones[15] == "ORG-spine.006"
    assert bone_maps.resolve_bone_map(metarig).scheme == "rigify-metarig"


def test_smplx_names():
    assert bone_maps.resolve_bone_map(bone_maps.SMPLX).bones[21] == "right_wrist"


def test_every_map_covers_the_22_joints_once():
    for names in (bone_maps.SMPL, bone_maps.SMPLX, bone_maps.MIXAMO, bone_maps.RIGIFY):
        assert len(names) == skeleton_data.NUM_JOINTS == len(set(names))


def test_incomplete_rig_names_what_is_missing():
    names = [n for n in bone_maps.MIXAMO if n not in ("LeftHand", "RightHand")]
    with pytest.raises(bone_maps.NotHumanoidError, match="lacks 2 bones: LeftHand, RightHand"):
        bone_maps.resolve_bone_map(names)
    with pytest.raises(bone_maps.NotHumanoidError, match="not a humanoid"):
        bone_maps.resolve_bone_map(["Bone", "Bone.001"])
