"""Renders of lamp_blender's mannequin mid-walk and mid-wave, for docs/blender.md.

    .venv/bin/python benchmarks/render_mannequin.py [--walk walk.npy] [--wave wave.npy] [--out docs]
        [--size 640x800] [--engine workbench|eevee]

Builds the SMPL-style armature with its mannequin (rig.create_smpl_armature) in an empty scene with a
floor, keys each motion onto it as the add-on does (rig.write_action), and renders the middle frame
through a camera framed on the body (mid-walk: the feet furthest apart in the middle third of the
clip; mid-wave: the right hand highest there). Backface culling is on, so a part wound inside out
would show as a hole. The motions are joints files (T, 22, 3), HumanML3D axes, e.g.
from the bundle:

    .venv/bin/python -m backend generate "a person walks forward" --seconds 4 --out walk.npy
    .venv/bin/python -m backend generate "a person waves with the right hand" --seconds 4 --out wave.npy

or, without --walk / --wave, a synthetic walk and wave made here (forward kinematics of the rig's
skeleton, no backend). Runs on the bpy module; Workbench renders without a GPU in seconds.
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

from lamp_blender import mannequin, rig, skeleton_data  # noqa: E402

J = {name: index for index, name in enumerate(skeleton_data.JOINT_NAMES)}


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    return np.array(
        [
            [c + x * x * (1 - c), x * y * (1 - c) - z * s, x * z * (1 - c) + y * s],
            [y * x * (1 - c) + z * s, c + y * y * (1 - c), y * z * (1 - c) - x * s],
            [z * x * (1 - c) - y * s, z * y * (1 - c) + x * s, c + z * z * (1 - c)],
        ]
    )


def _forward_kinematics(local: np.ndarray, root: np.ndarray) -> np.ndarray:
    """(T, 22, 3) joints (Y-up) of the rig's rest skeleton under local rotations (T, 22, 3, 3)."""
    offsets = skeleton_data.rig_rest_offsets()
    frames = len(local)
    world = np.zeros((frames, 22, 3, 3))
    joints = np.zeros((frames, 22, 3))
    for joint, parent in enumerate(skeleton_data.PARENTS):
        if parent < 0:
            world[:, joint] = local[:, joint]
            joints[:, joint] = root
        else:
            world[:, joint] = world[:, parent] @ local[:, joint]
            joints[:, joint] = joints[:, parent] + np.einsum("tij,j->ti", world[:, parent], offsets[joint])
    joints[..., 1] -= joints[..., 1].min(axis=1, keepdims=True)  # the lowest joint on the floor
    return joints


def synthetic_walk(frames: int = 80) -> np.ndarray:
    """A walk forward (+Z) at 1.2 m/s, 1.1 s a cycle, arms down and swinging against the legs."""
    t = np.arange(frames) / skeleton_data.FPS
    phase = 2 * np.pi * t / 1.1
    local = np.broadcast_to(np.eye(3), (frames, 22, 3, 3)).copy()
    lateral = (1.0, 0.0, 0.0)  # HumanML3D: X is the character's left, Y up, Z its front
    for t_index, p in enumerate(phase):
        for side, sign in (("L", 1.0), ("R", -1.0)):
            swing = sign * np.sin(p)
            local[t_index, J[f"{side}_Hip"]] = _rotation(lateral, -0.45 * swing)  # negative: leg forward
            knee = 0.15 + 0.55 * max(0.0, np.sin(p * 1.0 + sign * np.pi / 2 + np.pi / 2)) ** 2
            local[t_index, J[f"{side}_Knee"]] = _rotation(lateral, knee)
            arm_down = _rotation((0.0, 0.0, 1.0), -sign * np.radians(80))  # from the T-pose
            local[t_index, J[f"{side}_Shoulder"]] = _rotation(lateral, 0.35 * swing) @ arm_down
            local[t_index, J[f"{side}_Elbow"]] = _rotation(lateral, -0.35 - 0.15 * max(0.0, -swing))
    root = np.stack([np.zeros(frames), 0.95 + 0.02 * np.cos(2 * phase), 1.2 * t], axis=-1)
    return _forward_kinematics(local, root)


def synthetic_wave(frames: int = 80) -> np.ndarray:
    """Standing, the right hand raised beside the head and waving side to side at 1.5 Hz."""
    t = np.arange(frames) / skeleton_data.FPS
    local = np.broadcast_to(np.eye(3), (frames, 22, 3, 3)).copy()
    front = (0.0, 0.0, 1.0)
    local[:, J["L_Shoulder"]] = _rotation(front, -np.radians(80))  # the left arm down from the T-pose
    local[:, J["L_Elbow"]] = _rotation((1.0, 0.0, 0.0), -0.2)
    raise_arm = np.clip(t / 0.6, 0.0, 1.0)
    for index, time_s in enumerate(t):
        local[index, J["R_Shoulder"]] = _rotation(front, -np.radians(50) * raise_arm[index])
        wave = np.radians(25) * np.sin(2 * np.pi * 1.5 * time_s) * raise_arm[index]
        local[index, J["R_Elbow"]] = _rotation(front, -np.radians(85) * raise_arm[index] + wave)
    root = np.tile([0.0, 0.95, 0.0], (frames, 1))
    return _forward_kinematics(local, root)


def _scene(engine: str, size: tuple[int, int]):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    if engine == "eevee":
        names = [item.identifier for item in scene.render.bl_rna.properties["engine"].enum_items]
        scene.render.engine = "BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in names else "BLENDER_EEVEE"
    else:
        scene.render.engine = "BLENDER_WORKBENCH"
        shading = scene.display.shading
        shading.light, shading.color_type = "STUDIO", "MATERIAL"
        shading.show_shadows, shading.show_cavity = True, True
        shading.show_backface_culling = True  # a part wound inside out would show its far side: visible
        shading.shadow_intensity = 0.4
        scene.display.shadow_focus = 0.2
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.compression = 100
    world = bpy.data.worlds.new("World")
    world.color = (0.72, 0.76, 0.82)
    scene.world = world
    floor_mesh = bpy.data.meshes.new("Floor")
    half = 20.0
    floor_mesh.from_pydata([(-half, -half, 0), (half, -half, 0), (half, half, 0), (-half, half, 0)], [], [(0, 1, 2, 3)])
    floor_material = bpy.data.materials.new("Floor")
    floor_material.diffuse_color = (0.42, 0.45, 0.48, 1.0)
    floor_mesh.materials.append(floor_material)
    scene.collection.objects.link(bpy.data.objects.new("Floor", floor_mesh))
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.rotation_euler = (np.radians(40), np.radians(10), np.radians(30))
    sun.data.energy = 3.0
    scene.collection.objects.link(sun)
    return scene


def _frame_camera(scene, body, azimuth_degrees: float = 30.0, lens: float = 50.0) -> None:
    """A camera in front of the body (the rig faces -Y) and `azimuth_degrees` to its left side,
    looking at it, far enough that the body's height fills about 80% of the picture."""
    evaluated = body.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    points = np.array([evaluated.matrix_world @ v.co for v in mesh.vertices])
    evaluated.to_mesh_clear()
    low, high = points.min(axis=0), points.max(axis=0)
    centre = (low + high) / 2
    extent = max(high[2] - low[2], 0.5 * np.linalg.norm(high[:2] - low[:2]))
    camera_data = bpy.data.cameras.new("Camera")
    camera_data.lens = lens
    camera = bpy.data.objects.new("Camera", camera_data)
    scene.collection.objects.link(camera)
    aspect = scene.render.resolution_y / scene.render.resolution_x
    sensor = camera_data.sensor_width * min(1.0, aspect)  # the shorter side of the picture
    distance = extent / 0.8 / (sensor / lens)
    azimuth = np.radians(azimuth_degrees)
    direction = np.array([np.sin(azimuth), -np.cos(azimuth), 0.25])
    camera.location = tuple(centre + direction / np.linalg.norm(direction) * distance)
    look = centre - np.asarray(camera.location)
    from mathutils import Vector

    camera.rotation_euler = Vector(look).to_track_quat("-Z", "Y").to_euler()
    scene.camera = camera


def telling_frame(joints: np.ndarray, name: str) -> int:
    """The 0-based frame to show: mid-walk, the middle third's frame with the feet furthest apart;
    mid-wave, the middle third's frame with the right hand highest; else the middle frame."""
    third = len(joints) // 3
    middle = joints[third : max(third + 1, 2 * third)]
    if name == "walk":
        return third + int(np.argmax(np.linalg.norm(middle[:, J["L_Ankle"]] - middle[:, J["R_Ankle"]], axis=-1)))
    if name == "wave":
        return third + int(np.argmax(middle[:, J["R_Wrist"], 1]))
    return len(joints) // 2


def render(
    joints: np.ndarray, name: str, out: Path, engine: str, size: tuple[int, int], frame: int | None = None
) -> Path:
    scene = _scene(engine, size)
    obj = rig.create_smpl_armature(bpy.context)
    rig.write_action(obj, joints, name)
    rig.set_scene_rate(scene, len(joints))
    frame = telling_frame(joints, name) if frame is None else frame
    scene.frame_set(1 + frame)
    body = mannequin.mannequins_of(obj)[0]
    obj.hide_render = True
    _frame_camera(scene, body)
    path = out / f"mannequin_{name}.png"
    scene.render.filepath = str(path)
    start = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(
        f"{path}: frame {1 + frame} of {len(joints)}, {scene.render.engine}, {size[0]}x{size[1]}, "
        f"{time.perf_counter() - start:.1f} s",
        flush=True,
    )
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--walk", type=Path, help="joints .npy of a walk (default: a synthetic walk)")
    parser.add_argument("--wave", type=Path, help="joints .npy of a wave (default: a synthetic wave)")
    parser.add_argument("--out", type=Path, default=REPO / "docs")
    parser.add_argument("--size", default="640x800", help="WIDTHxHEIGHT")
    parser.add_argument("--engine", choices=("workbench", "eevee"), default="workbench")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    walk = np.load(args.walk).astype(np.float64) if args.walk else synthetic_walk()
    wave = np.load(args.wave).astype(np.float64) if args.wave else synthetic_wave()
    for joints, name in ((walk, "walk"), (wave, "wave")):
        if joints.ndim == 4:
            joints = joints[0]
        render(joints, name, args.out, args.engine, size)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]))
