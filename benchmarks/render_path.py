"""A render of the S-curve walk for docs: the mannequin walking along a visible Bezier curve, several
poses of one generated motion shown at once (onion skin), its pelvis track drawn on the floor.

    nice -n 19 .venv/bin/python benchmarks/render_path.py [--bundle models/default] [--seed 0]
        [--prompt "a person walks"] [--poses 9] [--out docs/path_s_curve_render.png] [--size 1280x720]
        [--engine workbench|eevee] [--joints FILE.npy] [--save-joints FILE.npy]

The path is the S of benchmarks/path_eval.py (x = 2 sin(2 pi z / 16) for z in 0..16 m, ground
axes; in Blender x = 2 sin(2 pi d / 16), y = -d), made as a Bezier curve with a control point every
2 m and automatic handles, bevelled so that it shows. It goes the way the Follow Path operator goes:
the curve sampled in world space (lamp_blender.path_motion.curve_world_points and checked_path), the
locomotion generated and warped onto it (backend.follow_path.generate_path_follow, as POST /v1/path
makes it; --save-joints keeps it, --joints reuses a motion so kept), and the answer keyed onto an armature
(path_motion.apply_path). Then each pose is one more SMPL-style armature with its mannequin, keyed
with that frame alone, lighter the earlier it is; the pelvis's ground track a thin blue line just
above the curve. Runs on the bpy module; Workbench renders without
a GPU.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.render_mannequin import _scene  # noqa: E402
from lamp_blender import mannequin, path_motion, retarget, rig  # noqa: E402


def s_curve_object(name: str = "S path"):
    """The S as a Bezier curve object on the floor, bevelled and coloured so that it renders."""
    data = bpy.data.curves.new(name, "CURVE")
    data.dimensions = "3D"
    data.bevel_depth, data.bevel_resolution = 0.035, 2
    along = np.linspace(0.0, 16.0, 9)
    spline = data.splines.new("BEZIER")
    spline.bezier_points.add(len(along) - 1)
    for point, distance in zip(spline.bezier_points, along):
        point.co = (2.0 * np.sin(2 * np.pi * distance / 16.0), -distance, 0.01)
        point.handle_left_type = point.handle_right_type = "AUTO"
    material = bpy.data.materials.new("Path")
    material.diffuse_color = (0.95, 0.45, 0.08, 1.0)
    data.materials.append(material)
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()
    return obj


def track_object(points: np.ndarray, name: str = "Pelvis track"):
    """A thin poly curve through (N, 3) world points (the pelvis's ground track)."""
    data = bpy.data.curves.new(name, "CURVE")
    data.dimensions = "3D"
    data.bevel_depth = 0.012
    spline = data.splines.new("POLY")
    spline.points.add(len(points) - 1)
    spline.points.foreach_set("co", np.concatenate([points, np.ones((len(points), 1))], axis=1).ravel())
    material = bpy.data.materials.new("Track")
    material.diffuse_color = (0.1, 0.25, 0.85, 1.0)
    data.materials.append(material)
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def generate(points: np.ndarray, prompt: str, seed: int, bundle: str) -> dict:
    """The POST /v1/path answer for these backend points, made in-process."""
    import torch

    from backend.follow_path import generate_path_follow
    from backend.service.engine import Engine

    torch.set_num_threads(1)
    engine = Engine(bundle, device="cpu", batching=False)
    start = time.perf_counter()
    result = generate_path_follow(engine, prompt, points, seed=seed)
    print(
        f"generated {len(result.joints)} frames ({result.seconds:.1f} s of locomotion at {result.speed:.2f} m/s "
        f"for {result.path_length:.1f} m) in {time.perf_counter() - start:.1f} s",
        flush=True,
    )
    engine.close()
    return {
        "samples": [{"seed": seed, "joints": result.joints}],
        "path_length": result.path_length,
        "speed": result.speed,
        "seconds": result.seconds,
        "reached_end": result.reached_end,
    }


def pose_armature(joints_frame: np.ndarray, shade: float, index: int):
    """An SMPL-style armature with its mannequin in one pose, its body `shade` (0 light .. 1 full)."""
    obj = rig.create_smpl_armature(bpy.context, name=f"Pose {index}")
    rig.write_action(obj, joints_frame[None], f"pose {index}")
    body = mannequin.mannequins_of(obj)[0]
    material = body.data.materials[0].copy()
    dark = np.array([0.45, 0.27, 0.13])  # a darker wood than the mannequin's own: the latest pose stands out
    light = np.array([0.93, 0.93, 0.95])
    material.diffuse_color = (*(light + (dark - light) * shade), 1.0)
    body.data.materials[0] = material
    obj.hide_render = True
    return obj


def frame_camera(scene, lens: float = 32.0) -> None:
    """From beside the S and above it, looking down its middle."""
    from mathutils import Vector

    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.data.lens = lens
    scene.collection.objects.link(camera)
    target = np.array([0.0, -8.0, 0.6])
    camera.location = tuple(target + np.array([13.5, 3.0, 8.5]))
    camera.rotation_euler = Vector(target - np.asarray(camera.location)).to_track_quat("-Z", "Y").to_euler()
    scene.camera = camera


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default=str(REPO / "models" / "default"))
    parser.add_argument("--prompt", default="a person walks")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--poses", type=int, default=9)
    parser.add_argument("--joints", type=Path, help="a motion saved by an earlier run (its .npy): not generated again")
    parser.add_argument("--save-joints", type=Path, help="keep the generated motion (.npy, float32 (T, 22, 3), Y up)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "path_s_curve_render.png")
    parser.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT")
    parser.add_argument("--engine", choices=("workbench", "eevee"), default="workbench")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    scene = _scene(args.engine, size)
    curve = s_curve_object()
    points = path_motion.checked_path(path_motion.curve_world_points(bpy.context, curve), (0.0, 0.0, 0.0))
    if args.joints is not None:
        joints = np.load(args.joints)
        answer = {
            "samples": [{"seed": args.seed, "joints": joints}],
            "path_length": 0.0,
            "speed": 0.0,
            "seconds": 0.0,
            "reached_end": True,
        }
    else:
        answer = generate(points, args.prompt, args.seed, args.bundle)
        joints = np.asarray(answer["samples"][0]["joints"], dtype=np.float32)
        if args.save_joints is not None:
            np.save(args.save_joints, joints)
    walker = rig.create_smpl_armature(bpy.context, name="Walker")
    action = path_motion.apply_path(bpy.context, walker, answer, args.prompt, curve.name, {})
    walker.hide_render = True
    for body in mannequin.mannequins_of(walker):
        body.hide_render = True  # the poses below show it
    frames = np.linspace(0, len(joints) - 1, args.poses).round().astype(int)
    for index, frame in enumerate(frames):
        pose_armature(joints[frame], 0.25 + 0.75 * index / max(len(frames) - 1, 1), index)
    pelvis = retarget.z_up_from_y_up(joints[:, 0].astype(np.float64))
    pelvis[:, 2] = 0.05  # just above the curve's tube, so that it shows where the two part
    track_object(pelvis)
    frame_camera(scene)
    scene.render.filepath = str(args.out)
    start = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(
        f"{args.out}: {len(frames)} poses of {len(joints)} frames ({action.name!r} along {curve.name!r}), "
        f"{scene.render.engine}, {size[0]}x{size[1]}, {time.perf_counter() - start:.1f} s",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]))
