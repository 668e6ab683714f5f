"""Counting repetitions in a motion: jumps, claps and kicks (per side), from joint positions alone.

    count_jumps(joints)              # pelvis-height peaks while airborne
    count_claps(joints)              # minima of the wrists' distance
    count_kicks(joints, "left")      # peaks of one ankle's height, in front of the body
    count_action(joints, "kick", side="left")
    jump_frames(joints) / clap_frames(joints) / kick_frames(joints, side): the frame of each event

joints: (T, 22, 3) global positions in HumanML3D's t2m joint order (backend.motion.skeleton.T2M),
Y up, metres, `fps` frames per second. Every threshold is a fraction of a body measure taken on the
clip itself (the leg: hip-knee plus knee-ankle; the shoulder width), so a child and an adult count
alike; the ground under the feet is the lowest foot joint's rolling minimum over +-0.75 s, so a clip
whose floor drifts (generated motion does) is measured from where its feet are.

How each threshold was chosen (`CountThresholds`, with the figures beside each): on the
procedural corpus (training.corpus: jumps 1-4 in place and forward, claps 1-6, kicks 1-2 per side,
counts known by construction; walks, jogs, runs, squats and waves as negatives), on real mocap (the
converted Bandai Namco takes, 5,942 clips with their mirrored copies: walks, runs, dashes, waves,
raised hands, bows, kicks, ...; CMU walks, hops and ballet leaps) and on 180 clips the default bundle
generated for counted prompts. `benchmarks/count_thresholds.py` prints every figure again. With
these thresholds: the corpus is counted exactly (111 of 111 clips, every counter); of the real clips
without such events, 2 of 634 runs show a jump, 22 of 1,164 waves and 4 of 428 walks a clap, none a
kick; the real kick take counts 1 and 2 kicks with the right leg, its mirrored copy with the left.

Speeds are the pelvis's horizontal speed averaged over 0.45 s, the fastest within +-0.5 s (a run's
first strides from standing are slow, the speed they lead into is not), in units of sqrt(g x leg)
(Froude scaling, as the caption checkers' cadence boundary: 1 is 2.84 m/s on a 0.82 m leg).

A run is a series of flights too, and what tells its strides from jumps is first the speed: of 3,172
airborne pelvis peaks of real runs and dashes, all but a handful (in 2 clips) came at 0.65 or more
(1st percentile 0.80), those of jumps below (generated: 99th percentile 0.31; CMU hops and ballet
leaps 0.35-0.60). Below 0.65 a flight is a jump, the feet together or not (a ballet leap splits
them). Faster, it is a jump only if it rises like one with the feet together: the corpus's broad
jumps rise by 0.39-0.46 leg with their feet within 0.04 leg of each other; of the real running
flights with their feet within 0.1 leg (1,238) none rose by more than 0.22. The same speed tells a
kick from a running leg's forward swing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from backend.motion.skeleton import T2M

ACTIONS = ("jump", "clap", "kick")
SIDES = ("left", "right")
PELVIS, L_HIP, R_HIP, L_KNEE, R_KNEE, L_ANKLE, R_ANKLE = 0, 1, 2, 4, 5, 7, 8
L_TOE, R_TOE, L_SHOULDER, R_SHOULDER, L_WRIST, R_WRIST = 10, 11, 16, 17, 20, 21
FOOT_JOINTS = (L_ANKLE, R_ANKLE, L_TOE, R_TOE)
GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class CountThresholds:
    """Each a fraction of a body measure of the clip, or a time."""

    # The ground under a frame: the lowest foot joint within this many seconds either side.
    ground_window_s: float = 0.75
    # Jump: a peak of the pelvis height that stands out by this much from the valleys on both sides
    # (the crouch before and the landing after). Jumps rise by 0.29 leg and more (generated: 5th
    # percentile; corpus 0.29-0.46); walks' and runs' bobs by 0.09-0.22 (those are then refused as
    # grounded or as too fast).
    jump_prominence_legs: float = 0.1
    # ... with even the lowest foot joint this high above the ground at the peak (~5 cm; the caption
    # checkers' flight margin): the peak of standing up between squats, or of a walk's bob, is on the ground.
    jump_lift_legs: float = 0.06
    # ... the pelvis slower than this (see the module docstring), its speed averaged over
    # `speed_window_s`, the fastest within +-`speed_reach_s`.
    jump_max_froude_speed: float = 0.65
    speed_window_s: float = 0.45
    speed_reach_s: float = 0.5
    # ... or, faster, a broad jump: a prominence of at least this with the feet (the higher of each
    # foot's ankle and toe) within `broad_jump_feet_legs` of each other in height at the peak.
    broad_jump_prominence_legs: float = 0.25
    broad_jump_feet_legs: float = 0.1
    # Two jumps are at least this far apart: a take-off, a flight of ~0.25 s and a landing.
    jump_min_separation_s: float = 0.3
    # Clap: a minimum of the wrists' distance below this many shoulder widths (~14 cm on the t2m
    # skeleton's 0.35 m): corpus claps close to 0.17-0.22, generated claps mostly to 0.10-0.38. Hands
    # that stop 0.5 shoulder widths apart (17 cm: the model's weaker claps) do not meet. Real waves
    # cross the wrists overhead at 0.29 and more (22 of 1,164 clips below 0.4: the counter's false claps).
    clap_close_shoulders: float = 0.4
    # ... that the hands open from, and open again after, by at least this much: real runs' and walks'
    # swinging hands pass within 0.42-0.58 of each other and open by 0.08-0.37 only; claps open by
    # 0.8 and more (corpus), 0.4 and more (generated, 95%). Hands held together do not open: no clap.
    clap_open_shoulders: float = 0.4
    # Claps are at least this far apart (generated claps repeat every ~0.4 s; applause ~0.2).
    clap_min_separation_s: float = 0.2
    # Kick: a peak of the ankle's height above the ground of at least this (generated kicks 0.35-0.83,
    # corpus 0.56-1.02, the real kick 1.2) ...
    kick_height_legs: float = 0.3
    # ... standing out from the ankle's height before and after by this much ...
    kick_prominence_legs: float = 0.2
    # ... with the ankle this far in front of the pelvis along the hips' facing: a walking or running
    # foot goes as high behind the body (real walks' ankle peaks reach 0.55 leg, runs' 0.86, none more
    # than 0.07 in front), a kick reaches forward (generated 0.28-0.80, corpus 0.62-0.78, real 0.83).
    kick_forward_legs: float = 0.2
    # Two kicks of one leg are at least this far apart.
    kick_min_separation_s: float = 0.4
    # A kick is made from (near) standing: the pelvis slower than this; a run's front leg swings high in
    # front at running speed (the corpus's runs do, at 0.91-1.32).
    kick_max_froude_speed: float = 0.65


DEFAULT_THRESHOLDS = CountThresholds()


def _joints(joints: np.ndarray, fps: float) -> np.ndarray:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (T2M.num_joints, 3):
        raise ValueError(f"joints: expected shape (T, {T2M.num_joints}, 3) in the t2m joint order, got {joints.shape}")
    if len(joints) < 3:
        raise ValueError(f"joints: need at least 3 frames to find a repetition, got {len(joints)}")
    if not np.isfinite(joints).all():
        raise ValueError("joints contain NaN or inf")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    return joints


def _side(side: str) -> str:
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return side


def leg_length(joints: np.ndarray) -> float:
    """Median over frames of hip-knee plus knee-ankle, averaged over both legs (metres)."""
    thigh = np.linalg.norm(joints[:, [L_KNEE, R_KNEE]] - joints[:, [L_HIP, R_HIP]], axis=-1)
    shin = np.linalg.norm(joints[:, [L_ANKLE, R_ANKLE]] - joints[:, [L_KNEE, R_KNEE]], axis=-1)
    return float(np.median((thigh + shin).mean(axis=1)))


def shoulder_width(joints: np.ndarray) -> float:
    return float(np.median(np.linalg.norm(joints[:, L_SHOULDER] - joints[:, R_SHOULDER], axis=-1)))


def ground_height(joints: np.ndarray, fps: float, window_s: float = DEFAULT_THRESHOLDS.ground_window_s) -> np.ndarray:
    """(T,) the ground under each frame: the lowest foot joint's minimum within +-window_s."""
    from scipy.ndimage import minimum_filter1d

    lowest = joints[:, FOOT_JOINTS, 1].min(axis=1)
    radius = max(1, int(round(window_s * fps)))
    return minimum_filter1d(lowest, size=2 * radius + 1, mode="nearest")


def _min_distance(seconds: float, fps: float) -> int:
    return max(1, int(round(seconds * fps)))


def pelvis_speed(
    joints: np.ndarray,
    fps: float,
    window_s: float = DEFAULT_THRESHOLDS.speed_window_s,
    reach_s: float = DEFAULT_THRESHOLDS.speed_reach_s,
) -> np.ndarray:
    """(T,) horizontal pelvis speed (m/s), averaged over `window_s` (a stride's sway and bob out), the
    fastest within +-reach_s of each frame (the first strides of a run from standing are slow, the
    speed they lead into is not)."""
    from scipy.ndimage import maximum_filter1d, uniform_filter1d

    step = np.linalg.norm(np.diff(joints[:, PELVIS][:, [0, 2]], axis=0), axis=-1) * fps
    average = uniform_filter1d(np.concatenate([step[:1], step]), _min_distance(window_s, fps), mode="nearest")
    return maximum_filter1d(average, 2 * _min_distance(reach_s, fps) + 1, mode="nearest")


def hip_forward(joints: np.ndarray) -> np.ndarray:
    """(T, 3) unit horizontal facing of the hips (HumanML3D's rule: up x the right-to-left hip line)."""
    across = joints[:, R_HIP] - joints[:, L_HIP]
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)
    forward[:, 1] = 0.0
    return forward / np.maximum(np.linalg.norm(forward, axis=-1, keepdims=True), 1e-9)


def jump_frames(joints: np.ndarray, fps: float = 20.0, thresholds: CountThresholds = DEFAULT_THRESHOLDS) -> np.ndarray:
    """Frames of the jumps' apexes: pelvis-height peaks (prominence, separation) at which the body is
    airborne, and not running (slow, or rising like a broad jump; see the module docstring)."""
    from scipy.signal import find_peaks

    joints = _joints(joints, fps)
    th = thresholds
    leg = leg_length(joints)
    ground = ground_height(joints, fps, th.ground_window_s)
    pelvis = joints[:, PELVIS, 1] - ground
    lowest = joints[:, FOOT_JOINTS, 1].min(axis=1) - ground
    speed = pelvis_speed(joints, fps, th.speed_window_s)
    peaks, found = find_peaks(
        pelvis, prominence=th.jump_prominence_legs * leg, distance=_min_distance(th.jump_min_separation_s, fps)
    )
    airborne = lowest[peaks] > th.jump_lift_legs * leg
    slow = speed[peaks] < th.jump_max_froude_speed * math.sqrt(GRAVITY * leg)
    feet = [joints[:, [ankle, toe], 1].max(axis=1) for ankle, toe in ((L_ANKLE, L_TOE), (R_ANKLE, R_TOE))]
    level = np.abs(feet[0] - feet[1])[peaks] < th.broad_jump_feet_legs * leg
    broad = level & (found["prominences"] >= th.broad_jump_prominence_legs * leg)
    return peaks[airborne & (slow | broad)]


def clap_frames(joints: np.ndarray, fps: float = 20.0, thresholds: CountThresholds = DEFAULT_THRESHOLDS) -> np.ndarray:
    """Frames at which the hands meet: minima of the wrists' distance that close below
    `clap_close_shoulders` and open by `clap_open_shoulders` on both sides."""
    from scipy.signal import find_peaks

    joints = _joints(joints, fps)
    th = thresholds
    distance = np.linalg.norm(joints[:, L_WRIST] - joints[:, R_WRIST], axis=-1) / shoulder_width(joints)
    minima, _ = find_peaks(
        -distance,
        height=-th.clap_close_shoulders,
        prominence=th.clap_open_shoulders,
        distance=_min_distance(th.clap_min_separation_s, fps),
    )
    return minima


def kick_frames(
    joints: np.ndarray, side: str, fps: float = 20.0, thresholds: CountThresholds = DEFAULT_THRESHOLDS
) -> np.ndarray:
    """Frames of one leg's kicks (side "left" or "right", the kicking leg): peaks of its ankle's height
    above the ground, high enough, prominent, in front of the pelvis, the body not running."""
    from scipy.signal import find_peaks

    joints = _joints(joints, fps)
    side = _side(side)
    th = thresholds
    ankle = L_ANKLE if side == "left" else R_ANKLE
    leg = leg_length(joints)
    height = joints[:, ankle, 1] - ground_height(joints, fps, th.ground_window_s)
    forward = np.einsum("td,td->t", joints[:, ankle] - joints[:, PELVIS], hip_forward(joints))
    peaks, _ = find_peaks(
        height,
        height=th.kick_height_legs * leg,
        prominence=th.kick_prominence_legs * leg,
        distance=_min_distance(th.kick_min_separation_s, fps),
    )
    slow = pelvis_speed(joints, fps, th.speed_window_s)[peaks] < th.kick_max_froude_speed * math.sqrt(GRAVITY * leg)
    return peaks[(forward[peaks] >= th.kick_forward_legs * leg) & slow]


def count_jumps(joints: np.ndarray, fps: float = 20.0, thresholds: CountThresholds = DEFAULT_THRESHOLDS) -> int:
    return int(len(jump_frames(joints, fps, thresholds)))


def count_claps(joints: np.ndarray, fps: float = 20.0, thresholds: CountThresholds = DEFAULT_THRESHOLDS) -> int:
    return int(len(clap_frames(joints, fps, thresholds)))


def count_kicks(
    joints: np.ndarray, side: str | None = None, fps: float = 20.0, thresholds: CountThresholds = DEFAULT_THRESHOLDS
) -> int:
    """Kicks of one leg, or of both together when side is None."""
    if side is None:
        return sum(count_kicks(joints, s, fps, thresholds) for s in SIDES)
    return int(len(kick_frames(joints, side, fps, thresholds)))


def count_action(
    joints: np.ndarray,
    action: str,
    side: str | None = None,
    fps: float = 20.0,
    thresholds: CountThresholds = DEFAULT_THRESHOLDS,
) -> int:
    """How often `action` ("jump", "clap", "kick") happens in the clip; `side` only for kicks
    (None: both legs)."""
    if action == "jump":
        return count_jumps(joints, fps, thresholds)
    if action == "clap":
        return count_claps(joints, fps, thresholds)
    if action == "kick":
        return count_kicks(joints, side, fps, thresholds)
    raise ValueError(f"action must be one of {ACTIONS}, got {action!r}")


def count_holds(
    joints: np.ndarray,
    action: str,
    count: int,
    side: str | None = None,
    fps: float = 20.0,
    thresholds: CountThresholds = DEFAULT_THRESHOLDS,
) -> bool:
    """Whether the clip does `action` exactly `count` times; for a kick with a side, with that leg
    and never with the other."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ValueError(f"count must be an integer >= 0, got {count!r}")
    if action == "kick" and side is not None:
        other = "right" if _side(side) == "left" else "left"
        return count_kicks(joints, side, fps, thresholds) == count and count_kicks(joints, other, fps, thresholds) == 0
    return count_action(joints, action, side, fps, thresholds) == count
