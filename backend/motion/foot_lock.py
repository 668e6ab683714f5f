"""Foot locking: planted feet stay where they landed.

Generated motion slides its feet while the contact channels say they are planted. On fitted joints
(rigid bones, see skeleton_fit) each foot's contact runs pin its ankle and toe to where the run
began, blended in and out over a few frames so nothing jumps; the leg is re-solved by analytic two-bone
IK with the original knee as the pole (its bend direction off the original hip-ankle line: bone
lengths stay exact and the knee keeps its side, so it cannot flip). Only where a pinned ankle is out of the leg's reach is the pelvis lowered, by just enough (at
most `max_drop`), eased over neighbouring frames, with the whole upper body carried along. The lock
never sinks a motion: no joint goes below the floor (y = 0) unless it already was, and then by no
more than it was (1 mm of slack).

Contacts are HumanML3D's channels (T-1, 4) or (T, 4): left ankle, left toe, right ankle, right toe;
a foot is planted where either of its channels is > 0.5.

Which contacts to give it: generated motion's own channels (features 259:263, HumanML3D's rule: any
foot joint slower than 0.89 m/s, i.e. a squared step under 0.002 m^2) mark 71% of the frames of the
default model's walks planted, heel lifts included (their channel-on ankles reach 7-9 cm above the
floor, 95th percentile), and pinning those squats every walk by the whole max_drop (the feet then
fall short of their anchors by up to a metre). Generation therefore locks `planted_contacts`: a foot
is planted where its ankle AND its toe each have the channel on, sit within 2 cm of their local
floor (the lowest that joint comes within +-0.5 s) and move under 0.3 m/s horizontally, for at least
3 frames in a row; the thresholds are measured on real mocap (see `planted_contacts`). A foot with
only its toe down (the heel lifting) or only its heel down (the toe still landing) is not planted:
the lock pins ankle and toe together, and pinning a rolling foot is what pulls the pelvis down.

In-painting: `keep_frames` are returned exactly as given; no foot is planted on them or within
2 x blend_frames of them, so neither a blend nor the pelvis easing reaches them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backend.motion.features import bone_lengths as measure_bone_lengths
from backend.motion.features import validate_joints
from backend.motion.skeleton import T2M
from backend.motion.skeleton_fit import bend_direction, body_forward, two_bone_ik, unit

LEGS = ((1, 4, 7, 10), (2, 5, 8, 11))  # (hip, knee, ankle, toe): left, right
LEG_JOINTS = (4, 5, 7, 8, 10, 11)  # what the IK places; every other joint moves with the pelvis
CHANNEL_JOINTS = (7, 10, 8, 11)  # the joints of HumanML3D's contact channels, in their order
FLOOR_SLACK = 1e-3  # the promise: no joint below min(0, its input height) - 1 mm
# Metres. Contacts that hold a foot far longer than a stance (HumanML3D's threshold marks any foot
# slower than 0.9 m/s as planted) would otherwise squat a generated walk by 23-32 cm to keep the
# feet reachable; past this the foot falls short instead (reported as drift).
MAX_DROP = 0.1
# planted_contacts (see its docstring for the measurements behind each)
PLANTED_HEIGHT = 0.02  # metres above the joint's local floor
PLANTED_SPEED = 0.3  # m/s horizontal
FLOOR_WINDOW_S = 0.5  # seconds either side of a frame: its local floor is the lowest the joint comes within
MIN_PLANT_FRAMES = 3  # shorter plants are dropped


@dataclass(frozen=True)
class LockResult:
    joints: np.ndarray  # (T, 22, 3) locked joints
    planted: np.ndarray  # (T, 2) bool, left / right foot planted
    locked_frames: tuple[int, int]  # planted frames per foot (left, right)
    max_drift: float  # metres: the farthest a planted ankle or toe ends from its anchor
    pelvis_lowered_frames: int  # frames where an anchor was out of reach and the pelvis went down
    max_pelvis_drop: float  # metres, after easing and the max_drop cap
    reverted_frames: int  # frames returned unlocked because the lock would have sunk a joint


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def contact_rows(contacts: np.ndarray, num_frames: int) -> np.ndarray:
    """(T, 4) float64 contacts, one row per frame: (T-1, 4) HumanML3D channels (row t the step t -> t+1)
    get their last row repeated for the last frame. ValueError for any other shape."""
    contacts = np.asarray(contacts, dtype=np.float64)
    if contacts.ndim != 2 or contacts.shape[1] != 4 or len(contacts) not in (num_frames - 1, num_frames):
        raise ValueError(f"contacts must have shape ({num_frames - 1}, 4) or ({num_frames}, 4), got {contacts.shape}")
    if len(contacts) == num_frames - 1:  # HumanML3D's channels describe the step t -> t+1; the last frame repeats
        contacts = np.concatenate([contacts, contacts[-1:]], axis=0) if len(contacts) else np.zeros((1, 4))
    return contacts


def planted_mask(contacts: np.ndarray, num_frames: int) -> np.ndarray:
    """(T, 2) bool per foot (left, right): its ankle or its toe channel is > 0.5."""
    on = contact_rows(contacts, num_frames) > 0.5
    return np.stack([on[:, 0] | on[:, 1], on[:, 2] | on[:, 3]], axis=-1)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """(T,) bool: True within `radius` frames of a True of mask."""
    out = mask.copy()
    for k in range(1, min(radius, len(mask)) + 1):
        out[k:] |= mask[:-k]
        out[:-k] |= mask[k:]
    return out


def _drop_short_runs(mask: np.ndarray, min_frames: int) -> np.ndarray:
    out = mask.copy()
    for first, last in runs(mask):
        if last - first + 1 < min_frames:
            out[first : last + 1] = False
    return out


def joints_down(
    joints: np.ndarray,
    contacts: np.ndarray,
    fps: float = T2M.fps,
    height: float = PLANTED_HEIGHT,
    speed: float = PLANTED_SPEED,
    window_s: float = FLOOR_WINDOW_S,
) -> np.ndarray:
    """(T, 4) bool in the channels' order (left ankle, left toe, right ankle, right toe): the joint is
    down on frame t (see `planted_contacts`)."""
    given = validate_joints(joints, T2M, min_frames=1)
    num_frames = len(given)
    rows = contact_rows(contacts, num_frames)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    for name, value in (("height", height), ("speed", speed), ("window_s", window_s)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    if num_frames < 2:  # no step, no speed: nothing is known to be still
        return np.zeros((num_frames, 4), bool)
    from scipy.ndimage import minimum_filter1d

    feet = list(CHANNEL_JOINTS)
    y = given[:, feet, 1]
    window = int(round(window_s * fps))
    floor = minimum_filter1d(y, size=2 * window + 1, axis=0, mode="nearest")
    step = np.diff(given[:, feet][..., [0, 2]], axis=0)
    horizontal = np.linalg.norm(step, axis=-1) * fps
    horizontal = np.concatenate([horizontal, horizontal[-1:]], axis=0)  # frame t: the step t -> t+1
    return (rows > 0.5) & (y - floor <= height) & (horizontal < speed)


def planted_contacts(
    joints: np.ndarray,
    contacts: np.ndarray,
    fps: float = T2M.fps,
    height: float = PLANTED_HEIGHT,
    speed: float = PLANTED_SPEED,
    window_s: float = FLOOR_WINDOW_S,
    min_frames: int = MIN_PLANT_FRAMES,
) -> np.ndarray:
    """(T, 4) contacts (0 / 1, HumanML3D's channel order) for `foot_lock`: where a planted foot is.

    joints (T, 22, 3) as they will be locked (fitted), contacts HumanML3D's channels (T-1, 4) or (T, 4)
    (a generated clip's features[:, 259:263]), `fps` the joints' frame rate. A joint (ankle, toe) is
    down on frame t where
    - its channel says contact (> 0.5),
    - it is within `height` metres of its local floor: the lowest it comes within +-`window_s` of t
      (a floor per joint and per moment: an ankle rests higher than a toe, and a clip's floor may
      tilt), and
    - it moves horizontally slower than `speed` m/s over the step t -> t+1 (the last frame: the step
      into it).
    A foot is planted where its ankle and its toe are both down, for at least `min_frames` frames in a
    row; both its channels are 1 there, 0 elsewhere.

    The thresholds, measured by benchmarks/planted_contacts_real.py (real mocap: every 4th Bandai
    Namco walk, every 2nd run, every 20th other take, originals only; the 14 CMU clips of cmu_kit14;
    generated: 16 walks of the default bundle, "a person walks forward", 6 s, seeds 0-15):
    - height 2 cm: real joints standing still (channel on, under 0.1 m/s) sit within 1.3 cm (Bandai
      walks) and 2.0 cm (CMU walks) of their local floor (99th percentile); the rule keeps 98.9% and
      97.0% of those still flat feet. Above one floor for the whole clip the CMU walks' still joints
      sit up to 6.6 cm (95th percentile): those takes' floor tilts by about 2%.
    - speed 0.3 m/s: about the 90th percentile of real walking joints that are on and down (Bandai
      walks 0.27 m/s, CMU walks 0.28). The model's planted feet slide at 0.15-0.2 m/s: at 0.2 m/s the
      rule plants 11% of the walks' frames and leaves the sliding at 0.187 m/s; at 0.3 it plants 28%
      and the lock brings it from 0.197 to 0.050 (real: Bandai walks 0.045, CMU walks 0.071).
    - ankle AND toe: with either one the toes of lifting heels keep the foot planted, and the lock
      lowers the pelvis by 7.0 cm in the median walk (by max_drop in some, by > 2 cm on 23% of the
      frames); with both, 2.8 cm (at most 4.6, > 2 cm on 3.4%).
    - 3 frames: 58% of the plants in real runs are 1-2 frames; locking those too lowers the pelvis by
      > 2 cm on 26% of the runs' frames (with the minimum, 7%).
    """
    if int(min_frames) != min_frames or min_frames < 1:
        raise ValueError(f"min_frames must be a positive integer, got {min_frames}")
    down = joints_down(joints, contacts, fps, height, speed, window_s)
    out = np.zeros(down.shape)
    for f in range(2):
        foot = _drop_short_runs(down[:, 2 * f] & down[:, 2 * f + 1], int(min_frames))
        out[foot, 2 * f : 2 * f + 2] = 1.0
    return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(first, last)] of every run of True in mask (T,), inclusive, in order."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(s), int(e) - 1) for s, e in zip(edges[::2], edges[1::2])]


def _foot_targets(ankle: np.ndarray, toe: np.ndarray, foot_runs: list[tuple[int, int]], blend: int):
    """Per frame ankle and toe targets (T, 3), the lock weight (T,) and the anchors (T, 2, 3; NaN off runs).

    Inside a run the targets are the run's first-frame positions, lifted as one piece onto the floor
    if they were below it. Around it they ease back to the input over `blend` frames, shortened to
    the gap before / after a neighbouring run so that a ramp never reaches into another run; where
    two ramps share a gap the blends compose, so the target stays continuous.
    """
    num_frames = len(ankle)
    ankle_target, toe_target = ankle.copy(), toe.copy()
    weight = np.zeros(num_frames)
    anchors = np.full((num_frames, 2, 3), np.nan)
    for k, (first, last) in enumerate(foot_runs):
        anchor = np.stack([ankle[first], toe[first]])
        anchor[:, 1] += max(0.0, -anchor[:, 1].min())
        gap_before = first - (foot_runs[k - 1][1] + 1) if k > 0 else first
        gap_after = (foot_runs[k + 1][0] - 1 - last) if k + 1 < len(foot_runs) else num_frames - 1 - last
        ramp_in, ramp_out = min(blend, gap_before), min(blend, gap_after)
        frames = np.arange(first - ramp_in, last + ramp_out + 1)
        outside = np.maximum(first - frames, frames - last).clip(min=0)
        ramp_length = np.where(frames < first, ramp_in, ramp_out)
        w = np.where(outside == 0, 1.0, smoothstep(1.0 - outside / (ramp_length + 1.0)))[:, None]
        ankle_target[frames] += w * (anchor[0] - ankle_target[frames])
        toe_target[frames] += w * (anchor[1] - toe_target[frames])
        weight[frames] = np.maximum(weight[frames], w[:, 0])
        anchors[first : last + 1] = anchor
    return ankle_target, toe_target, weight, anchors


def _needed_drop(hip: np.ndarray, target: np.ndarray, reach: float) -> np.ndarray:
    """(T,) how far the hip must go straight down for target to be within reach (0 if it is).

    When the target is horizontally beyond reach, down to the target's height (the most that
    lowering can do); when it is above the hip, lowering cannot help: 0.
    """
    height = hip[:, 1] - target[:, 1]
    horizontal = np.hypot(hip[:, 0] - target[:, 0], hip[:, 2] - target[:, 2])
    too_far = np.hypot(height, horizontal) > reach
    level = np.sqrt(np.clip(reach**2 - horizontal**2, 0.0, None))  # the hip height above target at full reach
    return np.where(too_far & (height > 0), np.maximum(height - level, 0.0), 0.0)


def _ease(required: np.ndarray, radius: int) -> np.ndarray:
    """(T,) an envelope >= required, equal where a frame needs the most: each frame's value spreads
    to `radius` neighbours on either side with smoothstep weights, so the pelvis eases down and up."""
    eased = required.copy()
    for k in range(1, radius + 1):
        w = smoothstep(1.0 - k / (radius + 1.0))
        eased[k:] = np.maximum(eased[k:], w * required[:-k])
        eased[:-k] = np.maximum(eased[:-k], w * required[k:])
    return eased


def _toe_above_floor(
    direction: np.ndarray, ankle_y: np.ndarray, floor_y: np.ndarray, length: float, fallback: np.ndarray
) -> np.ndarray:
    """(N, 3) the toe directions, tilted up (same heading, unit length) where the toe would dip below
    floor_y; fallback (N, 3) gives the heading of a direction that points straight down."""
    lowest = np.clip((floor_y - ankle_y) / length, -1.0, 1.0)  # the least Y component allowed
    low = direction[:, 1] < lowest
    horizontal = direction * np.array([1.0, 0.0, 1.0])
    heading = unit(horizontal, unit(fallback * np.array([1.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])))
    tilted = heading * np.sqrt(1.0 - lowest**2)[:, None] + lowest[:, None] * np.array([0.0, 1.0, 0.0])
    return np.where(low[:, None], tilted, direction)


def foot_lock(
    joints: np.ndarray,
    contacts: np.ndarray,
    bone_lengths: np.ndarray | None = None,
    blend_frames: int = 3,
    max_drop: float = MAX_DROP,
    keep_frames: np.ndarray | None = None,
) -> LockResult:
    """Pin planted feet of fitted joints (T, 22, 3) (see the module docstring).

    bone_lengths: (22,) the leg lengths the IK keeps; by default measured from the joints (the median
    over frames), which are the skeleton's when the joints come from `fit_to_skeleton`.
    max_drop: metres, the most the pelvis is lowered; beyond it a planted ankle falls short of its
    anchor (on the line toward it, at full reach) and `max_drift` says by how much.
    keep_frames: (T,) bool, frames returned exactly as given (a user's kept frames when in-painting):
    nothing is planted on them or within 2 x blend_frames of them (a blend and the pelvis easing each
    reach blend_frames), so the locked motion meets them without a jump.
    """
    given = validate_joints(joints, T2M, min_frames=1)
    num_frames = len(given)
    if int(blend_frames) != blend_frames or blend_frames < 0:
        raise ValueError(f"blend_frames must be a non-negative integer, got {blend_frames}")
    if not max_drop >= 0:
        raise ValueError(f"max_drop must be >= 0 metres, got {max_drop}")
    keep = np.zeros(num_frames, bool) if keep_frames is None else np.asarray(keep_frames)
    if keep.shape != (num_frames,) or keep.dtype != bool:
        raise ValueError(f"keep_frames must be a boolean array of shape ({num_frames},), got {keep.dtype} {keep.shape}")
    planted = planted_mask(contacts, num_frames) & ~_dilate(keep, 2 * int(blend_frames))[:, None]
    lengths = (
        np.median(measure_bone_lengths(given, T2M), axis=0)
        if bone_lengths is None
        else np.asarray(bone_lengths, dtype=np.float64)
    )
    if lengths.shape != (T2M.num_joints,) or not np.all(np.isfinite(lengths)) or np.any(lengths[1:] <= 0):
        raise ValueError(f"bone_lengths must be {T2M.num_joints} finite lengths, positive past the root")

    targets = [
        _foot_targets(given[:, a], given[:, t], runs(planted[:, f]), int(blend_frames))
        for f, (_, _, a, t) in enumerate(LEGS)
    ]
    required = np.zeros(num_frames)
    for (hip, knee, ankle, _), (ankle_target, _, weight, _) in zip(LEGS, targets):
        drop = _needed_drop(given[:, hip], ankle_target, lengths[knee] + lengths[ankle])
        # (a nanometre is rounding, not reach: such frames stay untouched)
        required = np.maximum(required, np.where((weight > 0) & (drop > 1e-9), drop, 0.0))
    carried = [j for j in range(T2M.num_joints) if j not in LEG_JOINTS]
    # the drop may take no carried joint below the floor (or below where it already was)
    room = np.minimum(np.maximum(given[:, carried, 1], 0.0).min(axis=1), max_drop)
    drop = np.minimum(_ease(required, int(blend_frames)), room)

    out = given.copy()
    out[:, carried, 1] -= drop[:, None]
    forward = body_forward(given)
    floor = np.minimum(given[..., 1], 0.0)  # the lowest each joint may go (before the 1 mm slack)
    for (hip, knee, ankle, toe), (ankle_target, toe_target, weight, _) in zip(LEGS, targets):
        active = (weight > 0) | (drop > 0)  # elsewhere the leg stays exactly as given
        # the pole is the input knee's bend direction (off its own hip-ankle line), not its position: a
        # pinned ankle moves that line, and a nearly straight knee could then fall on the other side
        bend = bend_direction(given[active, hip], given[active, knee], given[active, ankle], forward[active])
        out[active, knee], out[active, ankle], _ = two_bone_ik(
            out[active, hip],
            ankle_target[active],
            out[active, hip] + bend,
            lengths[knee],
            lengths[ankle],
            forward[active],
        )
        own = given[active, toe] - given[active, ankle]
        direction = unit(toe_target[active] - out[active, ankle], unit(own, forward[active]))
        direction = _toe_above_floor(direction, out[active, ankle, 1], floor[active, toe], lengths[toe], own)
        out[active, toe] = out[active, ankle] + lengths[toe] * direction

    # last resort (a knee pushed under the floor): that frame stays as it was
    sunk = np.any(out[..., 1] < floor - FLOOR_SLACK, axis=1)
    out[sunk] = given[sunk]
    out[keep] = given[keep]  # (already so: nothing reaches them; this makes "exactly" exact)

    drift = 0.0
    for f, (_, _, ankle, toe) in enumerate(LEGS):
        anchors = targets[f][3]
        on = planted[:, f] & ~sunk
        if on.any():
            drift = max(drift, float(np.linalg.norm(out[on][:, [ankle, toe]] - anchors[on], axis=-1).max()))
    return LockResult(
        joints=out,
        planted=planted,
        locked_frames=(int(planted[:, 0].sum()), int(planted[:, 1].sum())),
        max_drift=drift,
        pelvis_lowered_frames=int(np.sum(required > 0)),
        max_pelvis_drop=float(drop.max()) if num_frames else 0.0,
        reverted_frames=int(sunk.sum()),
    )


def planted_speed(joints: np.ndarray, planted: np.ndarray, fps: float = T2M.fps) -> float:
    """Mean horizontal speed (m/s) of each planted foot's ankle and toe over steps t -> t+1 that stay
    planted (NaN when there are none): the foot slide the lock removes."""
    joints = np.asarray(joints, dtype=np.float64)
    speeds = []
    for f, (_, _, ankle, toe) in enumerate(LEGS):
        both = planted[:-1, f] & planted[1:, f]
        step = joints[1:, [ankle, toe]][:, :, [0, 2]] - joints[:-1, [ankle, toe]][:, :, [0, 2]]
        speeds.append(np.linalg.norm(step[both], axis=-1).ravel() * fps)
    speeds = np.concatenate(speeds)
    return float(speeds.mean()) if speeds.size else float("nan")


def knee_bend(joints: np.ndarray) -> np.ndarray:
    """(T, 2) signed knee bend (radians) of the left and right leg: the angle from the thigh's direction
    to the shin's about the hips' left-right axis, positive for a normal (forward-pointing) knee; a
    knee flip changes its sign."""
    joints = np.asarray(joints, dtype=np.float64)
    lateral = unit(joints[:, 1] - joints[:, 2], np.array([1.0, 0.0, 0.0]))
    bends = []
    for hip, knee, ankle, _ in LEGS:
        thigh = joints[:, knee] - joints[:, hip]
        shin = joints[:, ankle] - joints[:, knee]
        sine = np.sum(np.cross(thigh, shin) * lateral, axis=-1)
        bends.append(np.arctan2(sine, np.sum(thigh * shin, axis=-1)))
    return np.stack(bends, axis=-1)
