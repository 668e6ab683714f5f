"""Stepping: walking, jogging and running in every direction, circles, and turning in place.

A gait is planned as a body path (arc length s(t) with a smooth speed ramp of at most about
3.5 m/s^2, heading along or across it) and a list of foot landings at a fixed step period. Each
landing puts the foot at the path point the body reaches PLACEMENT of the way through that
foot's ground contact (so it lands a little ahead and leaves well behind), beside the path by
the stance half-width; step length follows speed. A planted (flat) foot never moves; it then
rolls onto its toe (the toe stays put, the heel rises), arcs over the ground and strikes heel
first. The pelvis rides the path with a vertical bob (lowest in double support for walks,
highest in flight for runs), sways over the supporting foot and counter-rotates against the
shoulders; the arms swing opposite the legs. `steps` counts foot landings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backend.motion.skeleton import T2M
from training.corpus.actions import STEP_PERIOD, Action
from training.corpus.synthesis.base import (
    Part,
    Person,
    State,
    frames_for,
    gaussian_smooth,
    neutral_pose,
    smootherstep,
    smoothstep,
    standing_pelvis_height,
)
from training.corpus.synthesis.kinematics import (
    ANKLE_SOLE,
    FOOT_PITCH_FLAT,
    LEFT,
    RIGHT,
    SIDE_SIGN,
    TOE_SOLE,
    arm_from_angles,
    heading_vectors,
    toe_position,
)


@dataclass(frozen=True)
class SwingStyle:
    height: float  # arc height of the ankle (m)
    pivot: float  # extra toe-down pitch at toe-off (rad)
    heel: float  # toe-up pitch at heel strike (rad)
    pivot_fraction: float  # share of the swing spent rolling off the toe
    heel_fraction: float  # share of the swing spent on the heel strike


@dataclass(frozen=True)
class Gait:
    duty: float  # share of a stride a foot is planted (> 0.5: double support; < 0.5: flight)
    speed: dict  # forward speed by "slow" / "normal" / "fast" (m/s)
    swing: SwingStyle
    bob: float  # vertical pelvis amplitude (m)
    crouch: float  # how much lower than standing the pelvis rides (m)
    lean: float  # forward pelvis pitch at full speed (rad)
    trunk: float  # forward spine flexion at full speed (rad)
    arm_gain: float  # shoulder flexion per metre of fore-aft foot separation (rad/m)
    elbow: float  # elbow flexion while moving (rad)
    pelvis_twist: float  # pelvis yaw per metre of foot separation (rad/m)
    sway: float  # share of the support foot's lateral offset the pelvis follows
    sideways_step: float  # longest sideways step (m)
    heel_off: float  # share of a stride spent rolling onto the toe before it leaves the ground


GAITS = {
    "walk": Gait(
        0.62,
        {"slow": 0.9, "normal": 1.25, "fast": 1.5},
        SwingStyle(0.075, 0.9, 0.22, 0.2, 0.12),
        0.022,
        0.0,
        0.03,
        0.02,
        0.55,
        0.35,
        0.15,
        0.3,
        0.2,
        0.2,
    ),
    "jog": Gait(
        0.42,
        {"slow": 1.9, "normal": 2.3, "fast": 2.7},
        SwingStyle(0.13, 0.75, 0.12, 0.18, 0.08),
        0.03,
        0.035,
        0.08,
        0.05,
        0.7,
        1.35,
        0.12,
        0.15,
        0.28,
        0.08,
    ),
    "run": Gait(
        0.36,
        {"slow": 2.7, "normal": 3.2, "fast": 3.7},
        SwingStyle(0.2, 0.75, 0.08, 0.16, 0.06),
        0.04,
        0.05,
        0.14,
        0.08,
        0.85,
        1.5,
        0.1,
        0.1,
        0.3,
        0.06,
    ),
}
PLACEMENT = 0.34  # share of a foot's ground contact after which the body passes over it
TURN_STEP = SwingStyle(0.045, 0.15, 0.05, 0.15, 0.1)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def render_foot(n: int, stances: list[tuple[int, int, np.ndarray, float]], style: SwingStyle, side: int):
    """Ankle (n, 3), yaw (n,), pitch (n,) and grounded (n,) of one foot that is planted over
    each stance (start, end, ankle position, yaw) and swings in between; stances must cover frames
    0 and n-1. `grounded` marks frames where the foot bears weight: planted, rolling onto its toe
    or striking with the heel."""
    ankle = np.zeros((n, 3))
    yaw = np.zeros(n)
    pitch = np.full(n, FOOT_PITCH_FLAT)
    grounded = np.ones(n, dtype=bool)
    length = T2M.bone_lengths[10 if side == LEFT else 11]
    for start, end, position, foot_yaw in stances:
        ankle[start:end] = position
        yaw[start:end] = foot_yaw
    for (_, e0, p0, y0), (s1, _, p1, y1) in zip(stances[:-1], stances[1:]):
        if s1 <= e0:
            continue
        f = np.arange(e0, s1)
        u = (f - e0 + 1) / (s1 - e0 + 1)
        a, b = style.pivot_fraction, style.heel_fraction
        dyaw = _wrap(np.array(y1 - y0))
        toe0 = toe_position(np.asarray(p0)[None], np.array([y0]), np.array([FOOT_PITCH_FLAT]), side)[0]
        # toe-off: the toe stays put while the heel rises
        pitch_off = FOOT_PITCH_FLAT + style.pivot
        lift_dir = np.array([np.sin(y0) * np.cos(pitch_off), -np.sin(pitch_off), np.cos(y0) * np.cos(pitch_off)])
        a_end = toe0 - length * lift_dir
        w_a = smoothstep(u / a) if a > 0 else np.ones_like(u)
        p_a = FOOT_PITCH_FLAT + style.pivot * w_a
        dir_a = np.stack([np.sin(y0) * np.cos(p_a), -np.sin(p_a), np.cos(y0) * np.cos(p_a)], -1)
        ank_a = toe0 - length * dir_a
        # arc over the ground
        v = np.clip((u - a) / max(1.0 - a - b, 1e-6), 0.0, 1.0)
        sv = smoothstep(v)
        ank_b = a_end + (np.asarray(p1) - a_end) * sv[:, None]
        ank_b[:, 1] = a_end[1] + (p1[1] - a_end[1]) * v + style.height * np.sin(np.pi * v) ** 1.2
        p_b = pitch_off + (FOOT_PITCH_FLAT - style.heel - pitch_off) * sv
        # heel strike: the ankle arrives, the toes come down
        w_c = smoothstep((u - (1.0 - b)) / b) if b > 0 else np.ones_like(u)
        p_c = FOOT_PITCH_FLAT - style.heel * (1.0 - w_c)
        in_a, in_c = u < a, u >= 1.0 - b
        seg_ankle = np.where(in_a[:, None], ank_a, np.where(in_c[:, None], np.asarray(p1)[None], ank_b))
        seg_pitch = np.where(in_a, p_a, np.where(in_c, p_c, p_b))
        seg_yaw = y0 + dyaw * np.where(in_a, 0.0, np.where(in_c, 1.0, sv))
        # never let the toe or the ankle dip under the floor while the foot is in the air
        toe_y = seg_ankle[:, 1] - length * np.sin(seg_pitch)
        seg_ankle[:, 1] += np.maximum(TOE_SOLE - toe_y, 0.0)
        seg_ankle[:, 1] = np.maximum(seg_ankle[:, 1], ANKLE_SOLE)
        ankle[f], pitch[f], yaw[f] = seg_ankle, seg_pitch, seg_yaw
        grounded[f] = in_a | in_c
    return ankle, yaw, pitch, grounded


def stances_from_landings(
    n: int, initial: tuple[np.ndarray, float], landings: list[tuple[int, np.ndarray, float]], swing_frames: int
):
    """Stance list for one foot: planted at `initial` until its first swing, then at each landing
    (frame, position, yaw) until the next swing (or the end)."""
    stances = []
    start, pos, yaw = 0, initial[0], initial[1]
    for frame, new_pos, new_yaw in landings:
        lift = frame - swing_frames
        stances.append((start, max(lift, start + 1), pos, yaw))
        start, pos, yaw = frame, new_pos, new_yaw
    stances.append((start, n, pos, yaw))
    return stances


def _fore_aft(ankles: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T,) how far the left ankle is ahead of the right along the heading."""
    forward, _ = heading_vectors(yaw)
    return np.sum((ankles[:, LEFT] - ankles[:, RIGHT]) * forward, -1)


def apply_stepping_body(pose, gait: Gait, person: Person, fps: float, moving: np.ndarray, lean_sign: float = 1.0):
    """Arm swing, pelvis twist, trunk lean and elbow bend from the foot tracks; `moving` (T,) in [0, 1]."""
    n = pose.frames
    # the feet swap quickly in flight; the arms follow a smoothed version of their separation
    fore = gaussian_smooth(_fore_aft(pose.ankle, pose.yaw), 0.07 * fps)
    pose.yaw = pose.yaw - gait.pelvis_twist * fore
    pose.spine[:, 2] += 1.3 * gait.pelvis_twist * fore
    pose.pitch = pose.pitch + lean_sign * gait.lean * moving
    pose.spine[:, 0] += lean_sign * gait.trunk * moving
    pose.head[:, 1] -= 0.6 * lean_sign * (gait.lean + gait.trunk) * moving
    swing = np.clip(person.arm_swing * gait.arm_gain * fore, -0.9, 0.9)
    elbow = person.elbow_rest + (gait.elbow - person.elbow_rest) * moving
    chest_pitch = pose.pitch + pose.spine[:, 0]
    for side in (LEFT, RIGHT):
        # the left arm swings forward when the right foot is ahead, and vice versa
        flex = 0.04 + chest_pitch - SIDE_SIGN[side] * swing
        bend = elbow + 0.25 * np.maximum(flex - chest_pitch, 0.0)
        wrist, pole = arm_from_angles(flex, np.full(n, person.arm_abduction), bend, np.array([0.0, 0.0, 1.0]), side)
        pose.wrist[:, side], pose.elbow_pole[:, side] = wrist, pole


def _standing_height(person: Person, half_width: float) -> float:
    """Pelvis height of a person standing still with the given stance half-width."""
    ankles = np.array([[[half_width, ANKLE_SOLE, 0.0], [-half_width, ANKLE_SOLE, 0.0]]])
    return float(
        standing_pelvis_height(np.zeros((1, 3)) - np.array([0, 0, 0.01]), np.zeros(1), ankles, person.knee_ease)[0]
    )


def locomotion(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    """walk / jog / run in the action's direction for its number of steps."""
    family = action.family
    gait = GAITS[family]
    direction, steps, speed_name = action["direction"], action["steps"], action["speed"]
    period = STEP_PERIOD[family][speed_name] * person.tempo
    speed = gait.speed[speed_name] * person.step_scale * rng.uniform(0.95, 1.05)
    half_width = person.stance_half_width
    swing = gait.swing
    circle = direction in ("clockwise", "counterclockwise")
    if direction == "backward":
        speed *= 0.5
        swing = SwingStyle(swing.height * 0.8, 0.05, 0.0, 0.1, 0.15)  # toes reach back first
    if direction in ("left", "right"):
        speed = min(speed, gait.sideways_step * person.step_scale / period)
        half_width = max(half_width, 0.15)
        swing = SwingStyle(swing.height * 0.6, 0.1, 0.02, 0.15, 0.1)
    local_dir = {"forward": (0.0, 1.0), "backward": (0.0, -1.0), "left": (1.0, 0.0), "right": (-1.0, 0.0)}.get(
        direction, (0.0, 1.0)
    )

    if direction == "left":
        first = LEFT
    elif direction == "right":
        first = RIGHT
    else:
        first = int(rng.integers(2))
    # between two flat stances of a foot: rolling onto the toe (still on the ground), then the
    # flight of the foot; the planted (flat) part is the rest of the ground contact
    heel_off = gait.heel_off if direction == "forward" or circle else 0.04
    roll_time = 2.0 * period * heel_off
    swing_time = max(2.0 * period * (1.0 - gait.duty) + roll_time, 2.0 / fps)
    stance_time = 2.0 * period * gait.duty
    swing = SwingStyle(
        swing.height,
        swing.pivot,
        swing.heel,
        roll_time / swing_time + 0.35 * swing.pivot_fraction * (1 - roll_time / swing_time),
        swing.heel_fraction * (1 - roll_time / swing_time),
    )
    lead = rng.uniform(0.15, 0.3) * person.tempo
    landing_times = lead + swing_time + period * np.arange(steps)
    settle = rng.uniform(0.3, 0.45) * person.tempo
    n = frames_for(landing_times[-1] + settle, fps)
    times = np.arange(n) / fps

    # speed ramp: up over about one step, down so the body stops over the last landing
    t_a, t_b = lead - 0.05, landing_times[-1] + 0.5 * stance_time
    # humans speed up at about 3-4 m/s^2: a run takes several growing steps to get going
    ramp = max(period, 0.3, speed / 3.5)
    profile = np.minimum(smoothstep((times - t_a) / ramp), smoothstep((t_b - times) / ramp))
    fine = np.linspace(0.0, times[-1] + 1.0 / fps, 4 * n + 1)
    fine_profile = np.minimum(smoothstep((fine - t_a) / ramp), smoothstep((t_b - fine) / ramp))
    fine_s = np.concatenate([[0.0], np.cumsum(0.5 * (fine_profile[1:] + fine_profile[:-1]) * np.diff(fine))]) * speed
    distance = fine_s[-1]

    def s_of(t):
        return np.interp(t, fine, fine_s)

    yaw0 = state.yaw
    origin = state.centre
    fwd0, left0 = heading_vectors(np.array([yaw0]))
    if circle:
        turn_sign = 1.0 if direction == "counterclockwise" else -1.0
        curvature = turn_sign * 2.0 * np.pi / max(distance, 1e-6)

        def path(s):
            heading = yaw0 + curvature * s
            x = (np.cos(yaw0) - np.cos(heading)) / curvature
            z = (np.sin(heading) - np.sin(yaw0)) / curvature
            return origin + np.stack([x, np.zeros_like(s), z], -1), heading
    else:
        move = local_dir[0] * left0[0] + local_dir[1] * fwd0[0]

        def path(s):
            return origin + s[:, None] * move[None], np.full(s.shape, yaw0)

    swing_frames = max(2, int(round(swing_time * fps)))
    landings = ([], [])
    # a foot lands a little ahead of the body and leaves well behind it, rolled onto its toe
    stance_half = PLACEMENT * stance_time
    for k, t_land in enumerate(landing_times):
        side = first if k % 2 == 0 else 1 - first
        s_mid = s_of(np.array([t_land + stance_half]))
        point, heading = path(s_mid)
        _, lat = heading_vectors(heading)
        position = point[0] + lat[0] * SIDE_SIGN[side] * half_width
        position[1] = ANKLE_SOLE
        foot_yaw = float(heading[0] + SIDE_SIGN[side] * person.toe_out)
        frame = min(int(round(t_land * fps)), n - 1)
        landings[side].append((frame, position, foot_yaw))

    pose = neutral_pose(n, state, person)
    contacts = ([], [])
    grounded = np.ones((n, 2), dtype=bool)
    end_ankles, end_yaws = state.ankles.copy(), state.foot_yaw.copy()
    for side in (LEFT, RIGHT):
        stances = stances_from_landings(
            n, (state.ankles[side], float(state.foot_yaw[side])), landings[side], swing_frames
        )
        ankle, yaw, pitch, grounded[:, side] = render_foot(n, stances, swing, side)
        pose.ankle[:, side], pose.foot_yaw[:, side], pose.foot_pitch[:, side] = ankle, yaw, pitch
        pose.knee_pole[:, side] = np.stack([np.sin(yaw), np.full(n, 0.15), np.cos(yaw)], -1)
        contacts[side].extend((s, e) for s, e, _, _ in stances if e > s)
        end_ankles[side], end_yaws[side] = stances[-1][2], stances[-1][3]

    s_frames = s_of(times)
    centre, heading = path(s_frames)
    forward, lateral = heading_vectors(heading)
    # pelvis sways over whichever foot carries the weight
    planted = np.zeros((n, 2))
    for side in (LEFT, RIGHT):
        for s, e in contacts[side]:
            planted[s:e, side] = 1.0
    weight = planted.sum(1)
    support = np.einsum("ts,tsd->td", planted, pose.ankle) / np.maximum(weight, 1e-9)[:, None]
    side_offset = np.sum((support - centre) * lateral, -1)
    side_offset = np.where(weight > 0, side_offset, np.nan)
    idx = np.arange(n)
    good = ~np.isnan(side_offset)
    side_offset = np.interp(idx, idx[good], side_offset[good])
    sway = gaussian_smooth(gait.sway * side_offset, 0.06 * fps)
    pelvis = centre + lateral * sway[:, None] - 0.01 * forward
    pose.yaw = heading.copy()
    pose.roll = -1.5 * sway
    # vertical bob keyed to the landings
    all_landings = np.sort(np.concatenate([[f for f, _, _ in landings[s]] for s in (LEFT, RIGHT)]))
    last = np.maximum(np.searchsorted(all_landings, idx, side="right") - 1, 0)
    since = (idx - all_landings[last]) / fps
    if gait.duty > 0.5:
        wave = -0.5 * (1.0 + np.cos(2.0 * np.pi * (since - 0.1 * period) / period))
    else:
        wave = -np.cos(2.0 * np.pi * (since - stance_half) / period)
    wave = np.where(idx < all_landings[0], 0.0, wave)
    moving = profile
    h0 = _standing_height(person, half_width)
    height = h0 - gait.crouch * moving + person.bob * gait.bob * wave * moving
    pelvis[:, 1] = height
    pose.pelvis = pelvis
    lean_sign = -0.3 if direction == "backward" else (0.3 if direction in ("left", "right") else 1.0)
    apply_stepping_body(pose, gait, person, fps, moving, lean_sign)
    if circle:
        # lean into the curve
        pose.roll += -turn_sign * min(0.25, speed**2 / (9.81 * distance / (2 * np.pi))) * 0.5 * moving
    end = State(ankles=end_ankles, foot_yaw=end_yaws, yaw=float(path(np.array([distance]))[1][0]))
    return Part(pose=pose, contacts=contacts, end=end, meta={"grounded": grounded})


def turn(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    """Turn in place by stepping, leading with the foot on the turning side."""
    sign = 1.0 if action["direction"] == "left" else -1.0
    angle = np.deg2rad(action["angle"])
    steps = int(rng.choice([2, 3])) if action["angle"] == 90 else int(rng.choice([3, 4]))
    period = rng.uniform(0.36, 0.44) * person.tempo
    swing_time = 0.7 * period
    stance_time = 2 * period - swing_time
    lead = rng.uniform(0.12, 0.22) * person.tempo
    landing_times = lead + swing_time + period * np.arange(steps)
    settle = rng.uniform(0.25, 0.4) * person.tempo
    n = frames_for(landing_times[-1] + settle, fps)
    times = np.arange(n) / fps
    first = LEFT if sign > 0 else RIGHT
    centre = state.centre
    t_a, t_b = lead, landing_times[-1]

    def heading_of(t):
        return state.yaw + sign * angle * smootherstep((t - t_a) / (t_b - t_a))

    swing_frames = max(2, int(round(swing_time * fps)))
    landings = ([], [])
    for k, t_land in enumerate(landing_times):
        side = first if k % 2 == 0 else 1 - first
        heading = heading_of(t_land + 0.5 * stance_time) if k < steps - 1 else state.yaw + sign * angle
        _, lat = heading_vectors(np.array([heading]))
        position = centre + lat[0] * SIDE_SIGN[side] * person.stance_half_width
        position[1] = ANKLE_SOLE
        landings[side].append(
            (min(int(round(t_land * fps)), n - 1), position, float(heading + SIDE_SIGN[side] * person.toe_out))
        )
    # the last foot to move closes beside the other at the final heading
    pose = neutral_pose(n, state, person)
    contacts = ([], [])
    grounded = np.ones((n, 2), dtype=bool)
    end_ankles, end_yaws = state.ankles.copy(), state.foot_yaw.copy()
    for side in (LEFT, RIGHT):
        stances = stances_from_landings(
            n, (state.ankles[side], float(state.foot_yaw[side])), landings[side], swing_frames
        )
        ankle, yaw, pitch, grounded[:, side] = render_foot(n, stances, TURN_STEP, side)
        pose.ankle[:, side], pose.foot_yaw[:, side], pose.foot_pitch[:, side] = ankle, yaw, pitch
        pose.knee_pole[:, side] = np.stack([np.sin(yaw), np.full(n, 0.1), np.cos(yaw)], -1)
        contacts[side].extend((s, e) for s, e, _, _ in stances if e > s)
        end_ankles[side], end_yaws[side] = stances[-1][2], stances[-1][3]
    heading = heading_of(times)
    pose.yaw = heading
    pose.head[:, 0] += sign * 0.35 * np.sin(np.pi * np.clip((times - t_a + 0.15) / (t_b - t_a + 0.15), 0, 1))
    pose.spine[:, 2] += sign * 0.12 * np.sin(np.pi * np.clip((times - t_a) / (t_b - t_a), 0, 1))
    # weight over the feet: the pelvis follows the mean of the ankles
    mid = pose.ankle.mean(1)
    forward, _ = heading_vectors(heading)
    pelvis = gaussian_smooth(mid, 0.05 * fps) - 0.01 * forward
    pelvis[:, 1] = standing_pelvis_height(pelvis, heading, pose.ankle, person.knee_ease) - 0.01 * np.sin(
        np.pi * np.clip((times - t_a) / (t_b - t_a), 0, 1)
    )
    pose.pelvis = pelvis
    apply_stepping_body(pose, GAITS["walk"], person, fps, np.zeros(n) + 0.3)
    end = State(ankles=end_ankles, foot_yaw=end_yaws, yaw=float(state.yaw + sign * angle))
    return Part(pose=pose, contacts=contacts, end=end, meta={"grounded": grounded})
