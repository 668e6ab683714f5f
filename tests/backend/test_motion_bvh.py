"""BVH writing, read back through Blender's own BVH importer (the bpy module)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backend.motion.bvh import write_bvh
from backend.motion.skeleton import KIT, get_skeleton
from backend.motion.synthetic import random_motion

CMU = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "cmu_kit14"


def _blender_heads(path: Path, skeleton, frames: list[int]) -> np.ndarray:
    """(len(frames), J, 3) world positions of the pose-bone heads after Blender imports `path`."""
    bpy = pytest.importorskip("bpy")
    skel = get_skeleton(skeleton)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path))
    armatures = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    assert len(armatures) == 1
    heads = []
    for frame in frames:
        bpy.context.scene.frame_set(frame + 1)  # the importer starts at frame 1
        evaluated = armatures[0].evaluated_get(bpy.context.evaluated_depsgraph_get())
        heads.append([list(evaluated.matrix_world @ evaluated.pose.bones[name].head) for name in skel.joint_names])
    return np.array(heads)


def _to_blender(joints_m: np.ndarray) -> np.ndarray:
    """Blender's importer default axes (forward -Z, up Y): BVH (x, y, z) -> Blender (x, -z, y)."""
    return np.stack([joints_m[..., 0], -joints_m[..., 2], joints_m[..., 1]], axis=-1)


FRAMES = [0, 7, 19, 33]


@pytest.mark.parametrize("channel_order", ["ZYX", "XYZ"])
def test_blender_reads_back_a_t2m_clip(tmp_path, channel_order):
    joints = random_motion("t2m", 40, seed=1)
    path = write_bvh(tmp_path / "clip.bvh", joints, "t2m", channel_order=channel_order, position_channels="root")
    heads = _blender_heads(path, "t2m", FRAMES)
    assert np.abs(heads - _to_blender(joints[FRAMES])).max() < 1e-5


def test_blender_reads_back_a_kit_clip_in_metres(tmp_path):
    joints = random_motion("kit", 40, seed=2)
    path = write_bvh(tmp_path / "kit.bvh", joints, "kit")
    heads = _blender_heads(path, "kit", FRAMES)
    assert np.abs(heads - _to_blender(joints[FRAMES] / KIT.unit_scale)).max() < 1e-5


@pytest.mark.skipif(not (CMU / "new_joints").is_dir(), reason="../shared/data/cmu_kit14 is absent")
def test_blender_reads_back_real_humanml3d_joints(tmp_path):
    # HumanML3D's pelvis and shoulder triangles deform over a clip; position channels on their
    # children (the default) keep that exactly
    joints = np.load(CMU / "new_joints" / "CMU_02_09.npy")
    path = write_bvh(tmp_path / "real.bvh", joints, "t2m")
    frames = [0, 50, 120, len(joints) - 1]
    heads = _blender_heads(path, "t2m", frames)
    assert np.abs(heads - _to_blender(joints[frames])).max() < 1e-4


def test_blender_reads_back_stretching_bones_with_all_position_channels(tmp_path):
    joints = random_motion("t2m", 40, seed=3)
    wobble = 1 + 0.03 * np.sin(np.arange(40) / 3.0)[:, None, None]
    stretched = joints[:, :1] + (joints - joints[:, :1]) * wobble
    path = write_bvh(tmp_path / "stretch.bvh", stretched, "t2m", position_channels="all")
    heads = _blender_heads(path, "t2m", FRAMES)
    assert np.abs(heads - _to_blender(stretched[FRAMES])).max() < 1e-5


def test_bvh_structure_and_atomic_write(tmp_path):
    joints = random_motion("t2m", 12, seed=4)
    path = write_bvh(tmp_path / "sub" / "clip.bvh", joints, "t2m", fps=30, position_channels="root")
    text = path.read_text().splitlines()
    assert text[0] == "HIERARCHY"
    assert sum(line.strip().startswith(("ROOT", "JOINT")) for line in text) == 22
    assert sum(line.strip() == "End Site" for line in text) == 5  # feet, head, wrists
    assert "Frames: 12" in text and "Frame Time: 0.03333333" in text
    motion = text[text.index("MOTION") + 3 :]
    assert len(motion) == 12 and all(len(line.split()) == 6 + 21 * 3 for line in motion)
    assert [p.name for p in path.parent.iterdir()] == ["clip.bvh"]  # no temporary left behind


def test_bvh_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        write_bvh(tmp_path / "x.bvh", np.zeros((5, 21, 3)), "t2m")
    joints = random_motion("t2m", 5, seed=0)
    joints[2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_bvh(tmp_path / "x.bvh", joints, "t2m")
    with pytest.raises(ValueError, match="channel_order"):
        write_bvh(tmp_path / "x.bvh", random_motion("t2m", 5), "t2m", channel_order="XXY")
    assert not (tmp_path / "x.bvh").exists()


def _stretched_clip(frames: int = 40, seed: int = 5) -> np.ndarray:
    """A synthetic clip whose bones stretch and shrink from frame to frame by up to 10% (as the
    model's decoded joints do), each bone with its own rhythm."""
    from backend.motion.skeleton import T2M

    joints = random_motion("t2m", frames, seed=seed)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, size=T2M.num_joints)
    rate = rng.uniform(0.2, 0.6, size=T2M.num_joints)
    factor = 1 + 0.1 * np.sin(np.arange(frames)[:, None] * rate + phase)  # (T, J)
    stretched = joints.copy()
    for child, parent in enumerate(T2M.parents):
        if parent >= 0:  # parents come before their children
            stretched[:, child] = stretched[:, parent] + (joints[:, child] - joints[:, parent]) * factor[:, child, None]
    return stretched


def _service_bvh_error(tmp_path: Path, joints: np.ndarray, name: str) -> float:
    """Metres: the largest distance of any joint in any frame between the joints and Blender's
    import of the BVH written with the options of `backend generate --bvh` (write_bvh with the
    skeleton and its fps, every other option at its default)."""
    from backend.motion.skeleton import T2M

    path = write_bvh(tmp_path / f"{name}.bvh", joints, skeleton="t2m", fps=T2M.fps)
    frames = list(range(len(joints)))
    return float(np.linalg.norm(_blender_heads(path, "t2m", frames) - _to_blender(joints), axis=-1).max())


def test_blender_reproduces_a_finished_clip_to_a_centimetre_and_the_fit_is_what_makes_it_hold(tmp_path):
    from backend.motion.features import bone_lengths
    from backend.motion.skeleton_fit import fit_to_skeleton

    stretched = _stretched_clip()
    assert np.ptp(bone_lengths(stretched)[:, 1:], axis=0).max() > 0.02  # the stretch is there
    fitted = fit_to_skeleton(stretched).joints  # what users get, before any foot lock
    fitted_error = _service_bvh_error(tmp_path, fitted, "fitted")
    unfitted_error = _service_bvh_error(tmp_path, stretched, "unfitted")
    print(
        f"Blender import vs joints, largest error: fitted {fitted_error * 1000:.4f} mm, "
        f"unfitted {unfitted_error * 1000:.1f} mm"
    )
    assert fitted_error < 0.01  # the 1 cm; in fact far below
    assert fitted_error < 1e-4
    # rigid rest offsets cannot follow stretching bones: the same options fall far short without the fit
    assert unfitted_error > 10 * fitted_error and unfitted_error > 0.005
