"""The BVH reader: parsing, forward kinematics, units, resampling and the SMPL-order joint maps."""

import numpy as np
import pytest

from backend.motion.bvh import write_bvh
from backend.motion.bvh_read import BVHError, read_bvh, resample, smpl_joints
from backend.motion.joint_maps import BANDAI_NAMCO, CMU, MIXAMO, find_joint_map
from backend.motion.skeleton import get_skeleton
from backend.motion.synthetic import random_motion

T2M = get_skeleton("t2m")


def rigid_clip(frames: int = 30, seed: int = 0) -> np.ndarray:
    """A rigid t2m clip (forward kinematics of the skeleton), metres, Y up."""
    return random_motion("t2m", frames, seed=seed)


def test_our_written_bvh_reads_back_as_the_joints(tmp_path):
    joints = rigid_clip()
    path = write_bvh(tmp_path / "clip.bvh", joints, position_channels="root")
    clip = read_bvh(path)
    assert clip.unit == "m" and clip.fps == pytest.approx(20.0)
    back = smpl_joints(clip)
    assert np.abs(back - joints).max() < 1e-4


def test_any_channel_order_position_channels_and_centimetres(tmp_path):
    # a root with positions, a child whose position channels replace its offset, rotations in XYZ order
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
  JOINT Chest
  {
    OFFSET 0 50 0
    CHANNELS 6 Zrotation Xposition Yposition Zposition Yrotation Xrotation
    End Site
    {
      OFFSET 0 10 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 100 0 0 0 90  0 0 40 0 0 0
10 100 0 90 0 0  0 0 40 0 0 0
"""
    path = tmp_path / "two.bvh"
    path.write_text(text)
    clip = read_bvh(path, unit="cm")
    assert clip.fps == pytest.approx(30.0, rel=1e-4)
    # frame 0: the root turned 90 degrees about Z, so the chest's (0, 40, 0) cm points along -X
    np.testing.assert_allclose(clip.positions[0, 1], [-0.40, 1.0, 0.0], atol=1e-9)
    # frame 1: turned 90 degrees about X: (0, 40, 0) -> (0, 0, 40), root moved 10 cm along X
    np.testing.assert_allclose(clip.positions[1, 1], [0.10, 1.0, 0.40], atol=1e-9)


def test_units_are_found_from_the_leg(tmp_path):
    joints = rigid_clip()
    for unit, scale in (("cm", 100.0), ("m", 1.0), ("inch", 1 / 0.0254)):
        path = write_bvh(tmp_path / f"{unit}.bvh", joints, scale=scale, position_channels="root")
        clip = read_bvh(path)
        assert clip.unit == unit
        assert np.abs(smpl_joints(clip) - joints).max() < 1e-4


def test_z_up_files_turn_to_y_up(tmp_path):
    joints = rigid_clip()
    z_up = joints[..., [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # Y-up -> Z-up (x, -z, y)
    path = tmp_path / "z.bvh"
    # write the Z-up clip through the writer's root-only layout, whose rest offsets are Y-up:
    # the positions are what count, so compare world positions after reading
    write_bvh(path, z_up, position_channels="all")
    back = smpl_joints(read_bvh(path, up="z"))
    assert np.abs(back - joints).max() < 1e-4


def test_resampling_keeps_linear_motion_exact():
    t = np.arange(31) / 30.0
    joints = np.zeros((31, 22, 3))
    joints[..., 2] = t[:, None] * 1.5
    out = resample(joints, 30.0, 20.0)
    assert out.shape == (21, 22, 3)
    np.testing.assert_allclose(out[:, 0, 2], np.arange(21) / 20.0 * 1.5, atol=1e-12)


@pytest.mark.parametrize("joint_map", [BANDAI_NAMCO, CMU, MIXAMO])
def test_joint_maps_are_found_by_name_with_namespaces(joint_map):
    names = ["mixamorig:" + n if joint_map is MIXAMO else n for n in sorted(joint_map.required())] + ["Extra"]
    assert find_joint_map(names) is joint_map


def test_a_file_no_map_fits_names_what_it_lacks(tmp_path):
    path = write_bvh(tmp_path / "clip.bvh", rigid_clip(), position_channels="root")
    text = path.read_text().replace("L_Wrist", "LeftPaw")
    path.write_text(text)
    with pytest.raises(BVHError, match="t2m lacks L_Wrist"):
        smpl_joints(read_bvh(path))


@pytest.mark.parametrize(
    "mangle, message",
    [
        (lambda s: s.replace("HIERARCHY", "HIERARCH"), "expected 'HIERARCHY'"),
        (lambda s: s[: s.index("MOTION")], "ends early"),
        (lambda s: s.replace("Frames: 30", "Frames: 31"), "fewer than 31 frames"),
        (lambda s: s.replace("Zrotation", "Wrotation", 1), "unknown channel"),
        (lambda s: s.replace("Frame Time: 0.05000000", "Frame Time: 0"), "frame time must be positive"),
    ],
)
def test_broken_files_are_refused_with_the_reason(tmp_path, mangle, message):
    path = write_bvh(tmp_path / "clip.bvh", rigid_clip(), position_channels="root")
    path.write_text(mangle(path.read_text()))
    with pytest.raises(BVHError, match=message):
        read_bvh(path)


def test_missing_file_and_folder_are_named(tmp_path):
    with pytest.raises(BVHError, match="no such file"):
        read_bvh(tmp_path / "nope.bvh")
    with pytest.raises(BVHError, match="is a folder"):
        read_bvh(tmp_path)
