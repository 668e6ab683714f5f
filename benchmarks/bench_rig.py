"""Applying one 196-frame motion to the SMPL-style armature: lamp_blender's path (numpy retarget +
bulk keys with keyframe_points.add / foreach_set) against the usual per-frame keyframe_insert of the
same values (both get the same vectorised retarget), and, for scale, against a frame-by-frame
pipeline (retarget one frame, pose, keyframe_insert). Target: at least 50 times faster. Runs on the
bpy module, no Blender UI.

    .venv/bin/python benchmarks/bench_rig.py [--frames 196] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from backend.motion.synthetic import random_motion  # noqa: E402
from lamp_blender import action_compat, rig  # noqa: E402


def motion(frames: int) -> np.ndarray:
    """A real HumanML3D-processed clip when the reference data is there (cropped/looped to `frames`),
    else a synthetic one; with generated-motion-like bone-length noise either way."""
    clip = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "cmu_kit14" / "new_joints" / "CMU_01_01.npy"
    joints = np.load(clip).astype(np.float64) if clip.is_file() else random_motion("t2m", frames, seed=0)
    joints = np.resize(joints, (frames,) + joints.shape[1:]) if len(joints) < frames else joints[:frames]
    return joints + np.random.default_rng(0).normal(scale=0.005, size=joints.shape)


def bulk(obj, joints) -> tuple[float, float]:
    """(seconds for retarget + keys, seconds for the keys alone)."""
    start = time.perf_counter()
    bone_map, values = rig.motion_for_rig(obj, joints)
    keys_start = time.perf_counter()
    rig.write_motion(obj, bone_map, values, "bulk")
    end = time.perf_counter()
    return end - start, end - keys_start


def per_frame_insert(obj, joints) -> tuple[float, float]:
    """Same retargeting, then the pose set and every channel keyed frame by frame."""
    start = time.perf_counter()
    bone_map, values = rig.motion_for_rig(obj, joints)
    keys_start = time.perf_counter()
    action = action_compat.new_action("insert", obj.name)
    action_compat.assign(obj, action)
    pose_bones = [obj.pose.bones[name] for name in bone_map.bones]
    for frame in range(values.quaternions.shape[0]):
        for joint, pose_bone in enumerate(pose_bones):
            pose_bone.rotation_quaternion = values.quaternions[frame, joint]
            pose_bone.keyframe_insert("rotation_quaternion", frame=frame + 1, group=pose_bone.name)
        pose_bones[0].location = values.root_location[frame]
        pose_bones[0].keyframe_insert("location", frame=frame + 1, group=pose_bones[0].name)
    end = time.perf_counter()
    return end - start, end - keys_start


def per_frame_pipeline(obj, joints) -> tuple[float, float]:
    """The loop of a frame-by-frame add-on: retarget one frame, pose it, keyframe_insert it."""
    start = time.perf_counter()
    bone_map = rig.humanoid_bone_map(obj)
    action = action_compat.new_action("per_frame", obj.name)
    action_compat.assign(obj, action)
    pose_bones = [obj.pose.bones[name] for name in bone_map.bones]
    previous = None
    for frame in range(len(joints)):
        _, values = rig.motion_for_rig(obj, joints[frame : frame + 1])
        quaternions = values.quaternions[0]
        if previous is not None:  # keep each bone's quaternion in the previous frame's hemisphere
            quaternions = np.where(
                np.sum(quaternions * previous, axis=-1, keepdims=True) < 0, -quaternions, quaternions
            )
        previous = quaternions
        for joint, pose_bone in enumerate(pose_bones):
            pose_bone.rotation_quaternion = quaternions[joint]
            pose_bone.keyframe_insert("rotation_quaternion", frame=frame + 1, group=pose_bone.name)
        pose_bones[0].location = values.root_location[0]
        pose_bones[0].keyframe_insert("location", frame=frame + 1, group=pose_bones[0].name)
    end = time.perf_counter()
    return end - start, end - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=196)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    joints = motion(args.frames)
    times = {"bulk": [], "keyframe_insert": [], "per_frame": []}
    for _ in range(args.repeats):
        for name, method in (("bulk", bulk), ("keyframe_insert", per_frame_insert), ("per_frame", per_frame_pipeline)):
            bpy.ops.wm.read_homefile(use_empty=True)
            obj = rig.create_smpl_armature(bpy.context)
            times[name].append(method(obj, joints))
    bulk_s, bulk_keys = (statistics.median(t[i] for t in times["bulk"]) for i in (0, 1))
    insert_s, insert_keys = (statistics.median(t[i] for t in times["keyframe_insert"]) for i in (0, 1))
    print(f"Blender {bpy.app.version_string}, {args.frames} frames x 22 bones, median of {args.repeats}")
    print(f"retarget (numpy, once):               {(bulk_s - bulk_keys) * 1000:8.1f} ms")
    print(f"keys, bulk (add + foreach_set):       {bulk_keys * 1000:8.1f} ms")
    print(f"keys, per-frame keyframe_insert:      {insert_keys * 1000:8.1f} ms")
    print(f"keys speed-up:                        {insert_keys / bulk_keys:8.0f}x")
    per_frame_s = statistics.median(t[0] for t in times["per_frame"])
    print(f"apply speed-up (retarget + keys): {insert_s / bulk_s:.0f}x (target >= 50x)")
    print(
        f"frame-by-frame pipeline (retarget + keyframe_insert per frame): {per_frame_s * 1000:.1f} ms, "
        f"{per_frame_s / bulk_s:.0f}x slower than lamp_blender's"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
