"""Paths in the file: a curve object (or a batch path file) as the polyline the backend's POST
/v1/path follows, and the one action made of its answer. Shared by the Follow Path operator and the
batch script.

A curve is read as Blender draws its centre line: its first spline evaluated through the depsgraph
at its own resolution (at least MIN_RESOLUTION points a segment), without bevel, extrusion or fill
(and without the curve object's modifiers: a copy of its curve data is evaluated), placed by the
curve object's evaluated world matrix (parents, constraints and animation included), then
resampled evenly along its length (every SPACING_M, coarser for paths so long that MAX_POINTS would
not reach). Cyclic splines are closed. Only the ground matters: the points are sent relative to the
armature's location, turned into the backend's Y-up frame (lamp_blender.retarget.y_up_from_z_up),
and the backend ignores their height (the motion walks on the armature's ground plane).
"""

from __future__ import annotations

import numpy as np

from . import action_compat, motions, retarget, rig, skeleton_data
from .limits import MAX_PATH_METRES
from .limits import MAX_PATH_POINTS as MAX_POINTS

SPACING_M = 0.05  # between resampled points: far finer than the warp's 0.3 m tangent window
MIN_RESOLUTION = 32  # evaluated points per spline segment, at least


def resample(points, spacing: float = SPACING_M, max_points: int = MAX_POINTS) -> np.ndarray:
    """(N, 3) points -> (M, 3) points evenly spaced along the polyline's length (its first and last
    point kept), every `spacing` metres or coarser so that M <= max_points. Repeated points are
    dropped first; ValueError when fewer than 2 distinct points remain or a value is not finite."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"a path needs (N, 3) points; got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("the path holds NaN or infinite coordinates")
    if len(points):
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
        points = points[keep]
    if len(points) < 2:
        raise ValueError("the path needs at least 2 distinct points")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    count = int(min(max_points, max(2, np.ceil(arc[-1] / spacing) + 1)))
    at = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(at, arc, points[:, axis]) for axis in range(3)], axis=-1)


def ground_length(points, ground_axes: tuple[int, int] = (0, 1)) -> float:
    """Metres along the path on the ground: Blender's XY plane by default (the backend ignores the
    height); `ground_axes=(0, 2)` for points in the backend's Y-up frame, as /v1/path measures."""
    points = np.asarray(points, dtype=np.float64)
    return float(np.sum(np.linalg.norm(np.diff(points[:, list(ground_axes)], axis=0), axis=1)))


def backend_ground_length(points) -> float:
    """Metres along points in the backend's frame (Y up) on its ground."""
    return ground_length(points, ground_axes=(0, 2))


def backend_points(world_points, origin) -> np.ndarray:
    """Z-up world points -> the backend's Y-up frame, relative to `origin` (the armature's location:
    motion plays relative to it, rig.motion_rest)."""
    return retarget.y_up_from_z_up(np.asarray(world_points, dtype=np.float64) - np.asarray(origin, dtype=np.float64))


def read_path_text(text: str) -> np.ndarray:
    """A batch path file's points in Blender's frame (metres, Z up): one `x y` (on the ground) or
    `x y z` a line, numbers separated by spaces, tabs or commas, blank lines and lines starting with
    # skipped, every line as wide as the first. (N, 3) float64; ValueError naming the line."""
    rows, width, first = [], None, None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.replace(",", " ").split()
        if len(fields) not in (2, 3):
            raise ValueError(f"line {number}: expected `x y` or `x y z` (metres, Blender's Z up); got {stripped!r}")
        if width is None:
            width, first = len(fields), number
        elif len(fields) != width:
            raise ValueError(
                f"line {number}: {len(fields)} numbers, but line {first} has {width}: every point is written alike"
            )
        try:
            values = [float(field) for field in fields]
        except ValueError:
            raise ValueError(f"line {number}: {stripped!r} holds something that is not a number") from None
        if not np.isfinite(values).all():
            raise ValueError(f"line {number}: {stripped!r} holds NaN or inf")
        rows.append(values + [0.0] * (3 - len(values)))
    if len(rows) < 2:
        raise ValueError(f"{len(rows)} point(s); a path needs at least 2 (one `x y` or `x y z` a line)")
    return np.asarray(rows, dtype=np.float64)


def checked_path(world_points, origin) -> np.ndarray:
    """World points (N, 3) -> the resampled backend points (M, 3) to send, checked as the backend
    checks them (ValueError naming the problem before anything is sent)."""
    points = resample(world_points)
    length = ground_length(points)
    if length < 1e-6:
        raise ValueError("the path goes straight up: it has no length on the ground")
    if length > MAX_PATH_METRES:
        raise ValueError(
            f"the path is {length:.1f} m long on the ground; the backend follows at most "
            f"{MAX_PATH_METRES:g} m (and what the prompt covers in 300 s)"
        )
    return backend_points(points, origin)


# -- curves (bpy) --------------------------------------------------------------------------------
def is_path_curve(obj) -> bool:
    """A curve object with a Bezier, NURBS or poly spline to follow."""
    return (
        obj is not None
        and obj.type == "CURVE"
        and len(obj.data.splines) > 0
        and obj.data.splines[0].type in ("BEZIER", "NURBS", "POLY")
    )


def curve_world_points(context, curve_obj) -> np.ndarray:
    """(N, 3) world points along the curve's first spline as Blender evaluates it (see the module
    docstring). A temporary copy of the curve (its centre line only) is evaluated and removed again:
    the file is left as it was."""
    import bpy

    if not is_path_curve(curve_obj):
        raise rig.RigError(
            f"'{getattr(curve_obj, 'name', curve_obj)}' is not a curve with a Bezier, NURBS or poly spline"
        )
    depsgraph = context.evaluated_depsgraph_get()
    matrix = np.array(curve_obj.evaluated_get(depsgraph).matrix_world, dtype=np.float64)
    data = curve_obj.data.copy()
    temp = None
    try:
        while len(data.splines) > 1:
            data.splines.remove(data.splines[len(data.splines) - 1])
        # the centre line only: a bevelled, extruded or filled curve would give its surface
        data.bevel_depth, data.extrude, data.offset = 0.0, 0.0, 0.0
        if hasattr(data, "bevel_mode"):
            data.bevel_mode = "ROUND"
        data.bevel_object, data.taper_object = None, None
        if data.dimensions == "2D":
            data.fill_mode = "NONE"
        data.resolution_u = max(data.resolution_u, MIN_RESOLUTION)
        spline = data.splines[0]
        spline.resolution_u = max(spline.resolution_u, MIN_RESOLUTION)
        cyclic = bool(spline.use_cyclic_u)
        temp = bpy.data.objects.new("LaMP path sample", data)
        context.scene.collection.objects.link(temp)
        context.view_layer.update()
        evaluated = temp.evaluated_get(context.evaluated_depsgraph_get())
        mesh = evaluated.to_mesh()
        try:
            local = np.zeros(len(mesh.vertices) * 3, dtype=np.float64)
            mesh.vertices.foreach_get("co", local)
            edges = np.zeros(len(mesh.edges) * 2, dtype=np.int64)
            mesh.edges.foreach_get("vertices", edges)
        finally:
            evaluated.to_mesh_clear()
    finally:
        if temp is not None:
            bpy.data.objects.remove(temp)
        bpy.data.curves.remove(data)
    local = local.reshape(-1, 3)
    edges = edges.reshape(-1, 2)
    count = len(local)
    chain = np.stack([np.arange(count - 1), np.arange(1, count)], axis=-1)
    if count < 2 or not np.array_equal(edges[: count - 1], chain):
        raise rig.RigError(
            f"the curve '{curve_obj.name}' does not evaluate to a line of points (it has "
            f"{count} points and {len(edges)} edges)"
        )
    if cyclic:
        local = np.concatenate([local, local[:1]])
    world = local @ matrix[:3, :3].T + matrix[:3, 3]
    return world


# -- the answer as an action ------------------------------------------------------------------------
def apply_path(context, obj, response: dict, prompt: str, curve_name: str, settings: dict):
    """The /v1/path answer as one action on armature `obj`, keyed from frame 1 at 20 fps, assigned,
    with the prompt (lamp_prompt), the curve's name (lamp_path_curve), the path's length, the prompt's
    speed, the seconds generated and whether the motion reached the path's end (lamp_path_length,
    lamp_path_speed, lamp_path_seconds, lamp_path_reached_end), the seed and `settings` as lamp_<key>.
    The scene is set to 20 fps over the motion. Returns the action; nothing is written when the
    answer or the rig is unusable (ValueError / RigError)."""
    ((seed, joints),) = motions.sample_joints(response)
    bone_map, motion = rig.motion_for_rig(obj, joints)  # may raise: nothing written yet
    fields = {}
    for key in ("path_length", "speed", "seconds"):
        value = response.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise ValueError(f"the backend answered the path without a number for {key!r}")
        fields[key] = float(value)
    name = motions.unique_action_name(prompt, seed, False, context.blend_data.actions.keys())
    action = rig.write_motion(obj, bone_map, motion, name, assign=False)
    action["lamp_prompt"] = prompt
    action["lamp_seed"] = int(seed)
    action["lamp_frames"] = int(len(joints))
    action["lamp_fps"] = float(skeleton_data.FPS)
    action["lamp_path_curve"] = curve_name
    action["lamp_path_length"] = fields["path_length"]
    action["lamp_path_speed"] = fields["speed"]
    action["lamp_path_seconds"] = fields["seconds"]
    action["lamp_path_reached_end"] = bool(response.get("reached_end", True))
    for key, value in settings.items():
        if value is not None:
            action[f"lamp_{key}"] = value
    action_compat.assign(obj, action)
    rig.set_scene_rate(context.scene, len(joints))
    return action
