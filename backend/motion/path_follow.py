"""Locomotion warped onto a path on the ground: the motion walks where the path goes.

    warp = warp_to_path(joints, path)                   # PathWarp: joints on the path, frames used
    followed = follow_path(joints, contacts, path)      # warped, then fitted and foot-locked once
    seconds_for_path(path_length(path), speed)          # how much locomotion the path needs

joints: (T, 22, 3) global positions in HumanML3D's t2m order, metres, Y up (backend.motion.skeleton);
the ground is the XZ plane. A path is a polyline on the ground: points (N, 2) as (x, z), or (N, 3)
in the same axes as the joints (their Y is ignored). Blender callers convert their Z-up points with
lamp_blender.retarget.y_up_from_z_up first ((x, y, z) -> (x, z, -y)), as the joints are.

The warp: the pelvis's ground track, smoothed over about a stride (`WarpConfig.smoothing_s`: the
pelvis sways side to side with every step), is the motion's travel line; each frame's travelled
distance along it becomes an arc length along the path. Every joint keeps its offset from the travel
line in the travel line's own frame (along, across, up), and that frame is turned onto the path's
tangent at that arc length: the whole body is rotated with the root, per frame, about +Y. So a
straight walk put on a straight path of its own direction is unchanged, the sway and the bob stay,
and the body faces the path as the source faced its own travel (a walk that crabs a few degrees still
does). The travel heading is the smoothed track's direction; where the source stands still it is held
from the nearest moving frame. The tangent is the path's direction over +-`corner_m` of arc, so a
coarse polyline's corners turn the body over a stride rather than in one frame.

Turning a planted foot with the body slides it (a foot 0.3 m ahead of the pelvis on a 3 m circle
moves ~15 cm/s while it should stand), so `follow_path` locks the feet once more, on the planted
frames the original motion had (`planted_contacts` of the unwarped joints and their contact
channels): the warp's speeds would hide some of them from the planted rule's 0.3 m/s.

What a follower is measured by (benchmarks/path_eval.py): `path_deviation` (RMS ground distance of
the pelvis to the path), `facing_error` (mean angle of the hips' facing to the tangent at the
pelvis's nearest path point) and planted-foot sliding (backend.motion.plausibility).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from backend.motion.skeleton import T2M

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

PELVIS = 0


@dataclass(frozen=True)
class WarpConfig:
    # Seconds (Gaussian sigma) the pelvis's ground track is smoothed over to give the travel line: a
    # walk sways at its stride frequency (~1 Hz, 2-3 cm), which 0.4 s attenuates to 4%.
    smoothing_s: float = 0.4
    # Below this speed (m/s) on the smoothed track the travel heading is not measured but held.
    moving_speed: float = 0.1
    # Arc length (m) either side of a point over which the path's tangent is taken.
    corner_m: float = 0.3


DEFAULT_WARP = WarpConfig()


@dataclass(frozen=True)
class PathWarp:
    joints: np.ndarray  # (F, 22, 3) float64 the first F frames of the motion, on the path
    frames: int  # F: frames used (up to where the travelled distance reaches the path's end)
    travelled: float  # metres the source travelled over those frames (its smoothed track)
    path_length: float  # metres
    reached_end: bool  # whether the motion travelled the whole path
    rotation: np.ndarray  # (F,) radians about +Y each frame was turned by


@dataclass(frozen=True)
class FollowedPath:
    joints: np.ndarray  # (F, 22, 3) float32 warped, fitted and (with foot_lock) locked
    warp: PathWarp
    planted: np.ndarray  # (F, 4) the planted contacts (from the unwarped motion) the lock used
    fit: dict  # FitResult.summary()
    lock: dict | None  # planted_frames, max_drift, max_pelvis_drop, reverted_frames (None: lock off)


# -- paths ---------------------------------------------------------------------------------------------
def ground_path(points: ArrayLike) -> np.ndarray:
    """(N, 2) float64 (x, z) of a path given as (N, 2) ground points or (N, 3) Y-up points, with
    repeated consecutive points dropped. ValueError for fewer than 2 distinct points, non-finite
    values or another shape."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"path must have shape (N, 2) ground (x, z) or (N, 3) Y-up points, got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("path contains NaN or inf")
    ground = points[:, [0, 2]] if points.shape[1] == 3 else points.copy()
    if len(ground) == 0:
        raise ValueError("path has no points")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(ground, axis=0), axis=-1) > 1e-9])
    ground = ground[keep]
    if len(ground) < 2:
        raise ValueError("path needs at least 2 distinct points")
    return ground


def _arc(ground: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ground, axis=0), axis=-1))])


def path_length(points: ArrayLike) -> float:
    """Metres along the path."""
    return float(_arc(ground_path(points))[-1])


def point_at(points: ArrayLike, arc: np.ndarray) -> np.ndarray:
    """(..., 2) the path's ground points at arc lengths `arc` (clamped to the path)."""
    ground = ground_path(points)
    lengths = _arc(ground)
    arc = np.clip(np.asarray(arc, dtype=np.float64), 0.0, lengths[-1])
    return np.stack([np.interp(arc, lengths, ground[:, 0]), np.interp(arc, lengths, ground[:, 1])], axis=-1)


def tangent_heading(points: ArrayLike, arc: np.ndarray, corner_m: float = DEFAULT_WARP.corner_m) -> np.ndarray:
    """(...) yaw (radians; +Z is 0, toward +X positive, as HumanML3D's facing) of the path's direction
    at arc lengths `arc`: from the point `corner_m` before to the one after (clamped to the ends)."""
    ground = ground_path(points)
    total = _arc(ground)[-1]
    arc = np.asarray(arc, dtype=np.float64)
    reach = min(max(corner_m, 1e-6), total / 2)
    before = point_at(ground, np.clip(arc - reach, 0.0, total - 2 * reach))
    after = point_at(ground, np.clip(arc + reach, 2 * reach, total))
    direction = after - before
    return np.arctan2(direction[..., 0], direction[..., 1])


def nearest_on_path(points: ArrayLike, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ground points xz (M, 2): (distance to the path (M,), arc length of the nearest path point (M,))."""
    ground = ground_path(points)
    lengths = _arc(ground)
    xz = np.asarray(xz, dtype=np.float64)
    start, step = ground[:-1], np.diff(ground, axis=0)  # (S, 2)
    squared = np.sum(step**2, axis=-1)
    along = np.clip(np.einsum("msd,sd->ms", xz[:, None] - start[None], step) / squared, 0.0, 1.0)  # (M, S)
    nearest = start[None] + along[..., None] * step[None]
    distance = np.linalg.norm(xz[:, None] - nearest, axis=-1)
    best = np.argmin(distance, axis=1)
    rows = np.arange(len(xz))
    return distance[rows, best], lengths[best] + along[rows, best] * np.sqrt(squared[best])


# -- the source's travel ----------------------------------------------------------------------------------
def _joints(joints: np.ndarray, min_frames: int = 2) -> np.ndarray:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (T2M.num_joints, 3):
        raise ValueError(f"joints: expected shape (T, {T2M.num_joints}, 3) in the t2m joint order, got {joints.shape}")
    if len(joints) < min_frames:
        raise ValueError(f"joints: need at least {min_frames} frames, got {len(joints)}")
    if not np.isfinite(joints).all():
        raise ValueError("joints contain NaN or inf")
    return joints


def _check_fps(fps: float) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    return float(fps)


def _smooth_track(points: np.ndarray, sigma: float) -> np.ndarray:
    """(T, 2) points Gaussian-smoothed over `sigma` frames, each end continued by its point reflection
    (2 p[0] - p[k]): a track that moves on at its ends is not pulled back toward them, so frame 0's
    travel point stays where the pelvis starts."""
    from scipy.ndimage import gaussian_filter1d

    if sigma <= 0 or len(points) < 2:
        return points.copy()
    pad = min(len(points) - 1, int(4 * sigma) + 1)
    before = 2 * points[0] - points[1 : pad + 1][::-1]
    after = 2 * points[-1] - points[-pad - 1 : -1][::-1]
    padded = np.concatenate([before, points, after])
    return gaussian_filter1d(padded, sigma, axis=0, mode="nearest")[pad : pad + len(points)]


@dataclass(frozen=True)
class Travel:
    track: np.ndarray  # (T, 2) the smoothed pelvis ground track (x, z)
    heading: np.ndarray  # (T,) yaw of its direction, unwrapped, radians
    distance: np.ndarray  # (T,) metres travelled along it from frame 0


def travel(joints: np.ndarray, fps: float = 20.0, config: WarpConfig = DEFAULT_WARP) -> Travel:
    """The motion's travel line (see the module docstring). ValueError when the motion never moves
    faster than `config.moving_speed` (it has no direction to turn)."""
    joints = _joints(joints)
    fps = _check_fps(fps)
    pelvis = joints[:, PELVIS][:, [0, 2]]
    sigma = config.smoothing_s * fps
    track = _smooth_track(pelvis, sigma)
    velocity = np.gradient(track, axis=0) * fps
    speed = np.linalg.norm(velocity, axis=-1)
    moving = speed > config.moving_speed
    if not moving.any():
        raise ValueError(
            f"the motion does not travel: its pelvis never moves faster than {config.moving_speed} m/s "
            f"(a path needs locomotion)"
        )
    frames = np.arange(len(track))
    measured = np.unwrap(np.arctan2(velocity[moving, 0], velocity[moving, 1]))
    # held from the nearest moving frame (np.interp holds the ends; in between it blends two headings)
    heading = np.interp(frames, frames[moving], measured)
    distance = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(track, axis=0), axis=-1))])
    return Travel(track=track, heading=heading, distance=distance)


def travelled_distance(joints: np.ndarray, fps: float = 20.0, config: WarpConfig = DEFAULT_WARP) -> float:
    """Metres the motion travels along its smoothed track (0 for a motion that stays put)."""
    try:
        return float(travel(joints, fps, config).distance[-1])
    except ValueError as error:
        if "does not travel" in str(error):
            return 0.0
        raise


def locomotion_speed(
    joints: np.ndarray, fps: float = 20.0, skip_s: float = 1.0, config: WarpConfig = DEFAULT_WARP
) -> float:
    """Steady travel speed (m/s): the distance along the smoothed track after the first `skip_s`
    seconds (a generated walk starts from standing), over the time it took."""
    joints = _joints(joints)
    fps = _check_fps(fps)
    distance = travel(joints, fps, config).distance
    first = min(int(round(skip_s * fps)), len(joints) // 2)
    duration = (len(joints) - 1 - first) / fps
    return float((distance[-1] - distance[first]) / duration) if duration > 0 else 0.0


def seconds_for_path(length: float, speed: float, margin: float = 1.15, start_s: float = 1.0) -> float:
    """Seconds of locomotion to cover `length` metres at a steady `speed` (m/s): the time at that
    speed, plus `start_s` for getting going, times `margin` (generated clips' speeds vary by ~10%
    between seeds; what is left over past the path's end is cut)."""
    for name, value in (("length", length), ("speed", speed), ("margin", margin)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float((length / speed + start_s) * margin)


# -- the warp ----------------------------------------------------------------------------------------------
def _rotate_about_y(xz: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 2) ground vectors (x, z) turned by `angle` about +Y (their yaw grows by it)."""
    cos, sin = np.cos(angle), np.sin(angle)
    x, z = xz[..., 0], xz[..., 1]
    return np.stack([x * cos + z * sin, -x * sin + z * cos], axis=-1)


def warp_to_path(joints: np.ndarray, path: ArrayLike, fps: float = 20.0, config: WarpConfig = DEFAULT_WARP) -> PathWarp:
    """The motion put onto the path (see the module docstring): frames up to where its travelled
    distance reaches the path's end (all of them when it falls short: `reached_end` False)."""
    joints = _joints(joints)
    ground = ground_path(path)
    moving = travel(joints, fps, config)
    total = float(_arc(ground)[-1])
    beyond = np.flatnonzero(moving.distance >= total)
    frames = int(beyond[0]) + 1 if len(beyond) else len(joints)
    arc = np.minimum(moving.distance[:frames], total)
    target_heading = np.unwrap(tangent_heading(ground, arc, config.corner_m))
    rotation = target_heading - moving.heading[:frames]
    # keep the rotation's turns continuous with the source's own (unwrap may start a whole turn off)
    rotation -= 2 * np.pi * np.round(rotation[0] / (2 * np.pi))
    offsets = joints[:frames][:, :, [0, 2]] - moving.track[:frames, None]
    placed = point_at(ground, arc)[:, None] + _rotate_about_y(offsets, rotation[:, None])
    out = joints[:frames].copy()
    out[..., 0], out[..., 2] = placed[..., 0], placed[..., 1]
    return PathWarp(
        joints=out,
        frames=frames,
        travelled=float(moving.distance[frames - 1]),
        path_length=total,
        reached_end=bool(len(beyond)),
        rotation=rotation,
    )


def follow_path(
    joints: np.ndarray,
    contacts: np.ndarray,
    path: ArrayLike,
    fps: float = 20.0,
    foot_lock: bool = True,
    config: WarpConfig = DEFAULT_WARP,
) -> FollowedPath:
    """Warp the motion onto the path, then fit it onto the skeleton and lock its planted feet once.

    joints: the unwarped locomotion (T, 22, 3), fitted or not, not foot-locked (the lock belongs after
    the warp); contacts: its HumanML3D contact channels (T-1, 4) or (T, 4) (a generated clip's decoded
    channels, or `features_from_joints(joints)[:, -4:]`). The feet are planted where the unwarped
    motion's were (`planted_contacts` of the unwarped joints), and the lock keeps its guarantees
    (`backend.motion.foot_lock`)."""
    from backend.motion import foot_lock as locking
    from backend.motion.skeleton_fit import fit_to_skeleton

    joints = _joints(joints)
    fps = _check_fps(fps)
    planted = locking.planted_contacts(joints, contacts, fps)
    warp = warp_to_path(joints, path, fps, config)
    lengths = np.asarray(T2M.bone_lengths, dtype=np.float64)
    fit = fit_to_skeleton(warp.joints, lengths)
    planted = planted[: warp.frames]
    out, lock = fit.joints, None
    if foot_lock:
        locked = locking.foot_lock(out, planted, bone_lengths=lengths)
        out = locked.joints
        lock = {
            "planted_frames": list(locked.locked_frames),
            "max_drift": locked.max_drift,
            "max_pelvis_drop": locked.max_pelvis_drop,
            "reverted_frames": locked.reverted_frames,
        }
    return FollowedPath(joints=out.astype(np.float32), warp=warp, planted=planted, fit=fit.summary(), lock=lock)


# -- measures ------------------------------------------------------------------------------------------------
def path_deviation(joints: np.ndarray, path: ArrayLike) -> float:
    """RMS ground distance (m) of the pelvis to the path over the frames."""
    joints = _joints(joints, min_frames=1)
    distance, _ = nearest_on_path(path, joints[:, PELVIS][:, [0, 2]])
    return float(np.sqrt(np.mean(distance**2)))


def facing_error(joints: np.ndarray, path: ArrayLike, corner_m: float = DEFAULT_WARP.corner_m) -> float:
    """Mean absolute angle (degrees) between the hips' facing (HumanML3D's: +Y x the right-to-left hip
    line) and the path's tangent at the pelvis's nearest path point."""
    from backend.motion.skeleton_fit import body_forward

    joints = _joints(joints, min_frames=1)
    forward = body_forward(joints)
    facing = np.arctan2(forward[:, 0], forward[:, 2])
    _, arc = nearest_on_path(path, joints[:, PELVIS][:, [0, 2]])
    error = np.angle(np.exp(1j * (facing - tangent_heading(path, arc, corner_m))))
    return float(np.degrees(np.abs(error)).mean())
