"""Actions done standing on planted feet: stand idle, wave, raise arms, clap, punch, stretch,
bow and look around. The feet never move; the arms are keyed in joint angles (so a raise sweeps
through space instead of cutting through the body) or, for claps and punches, as wrist targets.
"""

from __future__ import annotations

import numpy as np

from backend.motion.skeleton import T2M
from training.corpus.actions import Action
from training.corpus.synthesis.base import (
    Part,
    Person,
    State,
    frames_for,
    keyframes,
    smootherstep,
    still_part,
)
from training.corpus.synthesis.kinematics import (
    LEFT,
    NEUTRAL_DIRECTIONS,
    RIGHT,
    SIDE_SIGN,
    arm_from_angles,
    heading_vectors,
)

FORWARD = np.array([0.0, 0.0, 1.0])


def _sides(side: str) -> tuple[int, ...]:
    return {"left": (LEFT,), "right": (RIGHT,), "both": (LEFT, RIGHT)}[side]


def shoulder_in_chest(side: int) -> np.ndarray:
    """(3,) shoulder joint relative to the spine3 joint, in the chest frame (no shrug)."""
    collar, shoulder = (13, 16) if side == LEFT else (14, 17)
    return (
        T2M.bone_lengths[collar] * NEUTRAL_DIRECTIONS[collar]
        + T2M.bone_lengths[shoulder] * NEUTRAL_DIRECTIONS[shoulder]
    )


def _blend_arm(pose, side, weight, wrist, pole):
    w = weight[:, None]
    pose.wrist[:, side] = (1.0 - w) * pose.wrist[:, side] + w * wrist
    pose.elbow_pole[:, side] = (1.0 - w) * pose.elbow_pole[:, side] + w * pole


def _base(n: int, state: State, person: Person, rng, fps) -> Part:
    """Quiet standing (with a little idle life) on which a gesture is layered."""
    return still_part(n, state, person, rng, fps, amount=0.4)


def stand(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    n = frames_for(action["duration"] * person.tempo, fps)
    part = still_part(n, state, person, rng, fps, amount=rng.uniform(1.0, 1.8))
    pose = part.pose
    # now and then the hands rest on the hips or behind the back
    if rng.random() < 0.3:
        t = np.arange(n)
        w = np.clip(np.minimum(t / (0.6 * fps), (n - 1 - t) / (0.6 * fps)), 0, 1)
        w = smootherstep(w) if n > 1.5 * fps else np.zeros(n)
        for side in (LEFT, RIGHT):
            wrist, pole = arm_from_angles(
                np.full(n, -0.25), np.full(n, 0.45), np.full(n, 1.6), np.array([-SIDE_SIGN[side], 0.2, 0.6]), side
            )
            _blend_arm(pose, side, w, wrist, pole)
    return part


def wave(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    count = action["count"]
    raise_t = rng.uniform(0.45, 0.6) * person.tempo
    cycle = rng.uniform(0.38, 0.5) * person.tempo
    lower_t = rng.uniform(0.45, 0.6) * person.tempo
    n = frames_for(raise_t + count * cycle + lower_t, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps
    amp = rng.uniform(0.3, 0.45) * person.amplitude
    abduction = rng.uniform(1.6, 1.95)
    flexion = rng.uniform(0.15, 0.5)
    up = smootherstep(t / raise_t) * smootherstep((t[-1] - t) / lower_t)
    wave_phase = np.clip((t - raise_t) / (count * cycle), 0.0, 1.0)
    oscill = np.sin(2 * np.pi * count * wave_phase) * np.sin(np.pi * wave_phase) ** 0.3
    for k, side in enumerate(_sides(action["side"])):
        elbow = 1.57 + amp * oscill * (1 if k == 0 else -1)
        abd = person.arm_abduction + (abduction - person.arm_abduction) * up
        flex = 0.04 + (flexion - 0.04) * up
        bend = person.elbow_rest + (elbow - person.elbow_rest) * up
        hint = np.array([0.0, 1.0, 0.25])
        wrist, pole = arm_from_angles(flex, abd, bend, hint, side)
        pose.wrist[:, side], pose.elbow_pole[:, side] = wrist, pole
        pose.shrug[:, side] += 0.15 * up
    if action["side"] != "both":
        s = _sides(action["side"])[0]
        pose.spine[:, 1] += -SIDE_SIGN[s] * 0.05 * up  # lean away from the raised arm a little
        pose.head[:, 0] += SIDE_SIGN[s] * 0.1 * up
    return part


def raise_arms(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    up_t = rng.uniform(0.6, 0.8) * person.tempo
    hold = action["hold"] * person.tempo
    down_t = rng.uniform(0.6, 0.8) * person.tempo
    n = frames_for(up_t + hold + down_t, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps
    up = smootherstep(t / up_t) * smootherstep((t[-1] - t) / down_t)
    sideways = rng.random() < 0.4
    for side in _sides(action["side"]):
        if sideways:
            flex = 0.04 + (rng.uniform(0.2, 0.4) - 0.04) * up
            abd = person.arm_abduction + (rng.uniform(2.6, 2.9) - person.arm_abduction) * up
        else:
            flex = 0.04 + (rng.uniform(2.75, 3.0) - 0.04) * up
            abd = person.arm_abduction + (rng.uniform(0.1, 0.3) - person.arm_abduction) * up
        bend = person.elbow_rest + (rng.uniform(0.02, 0.15) - person.elbow_rest) * up
        wrist, pole = arm_from_angles(flex, abd, bend, FORWARD, side)
        pose.wrist[:, side], pose.elbow_pole[:, side] = wrist, pole
        pose.shrug[:, side] += 0.25 * up
    pose.head[:, 1] -= 0.1 * up
    return part


def stretch(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    up_t = rng.uniform(0.9, 1.2) * person.tempo
    hold = action["hold"] * person.tempo
    down_t = rng.uniform(0.8, 1.1) * person.tempo
    n = frames_for(up_t + hold + down_t, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps
    up = smootherstep(t / up_t) * smootherstep((t[-1] - t) / down_t)
    reach = 0.5 + 0.5 * np.sin(np.pi * np.clip((t - up_t) / max(hold, 1e-3), 0, 1))  # reach higher mid-hold
    sway = rng.uniform(-0.12, 0.12) * np.sin(np.pi * np.clip((t - up_t) / max(hold, 1e-3), 0, 1))
    for side in (LEFT, RIGHT):
        flex = 0.04 + (rng.uniform(2.9, 3.05) - 0.04) * up
        abd = person.arm_abduction + (0.05 - person.arm_abduction) * up
        bend = person.elbow_rest * (1 - up)
        wrist, pole = arm_from_angles(flex, abd, bend, FORWARD, side)
        pose.wrist[:, side], pose.elbow_pole[:, side] = wrist, pole
        pose.shrug[:, side] += (0.25 + 0.1 * reach) * up
    pose.spine[:, 0] -= 0.15 * up * person.amplitude  # arch back
    pose.spine[:, 1] += sway * up
    pose.head[:, 1] -= 0.25 * up
    return part


def clap(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    count = action["count"]
    lift_t = rng.uniform(0.45, 0.6) * person.tempo
    period = rng.uniform(0.36, 0.46) * person.tempo
    lower_t = rng.uniform(0.4, 0.55) * person.tempo
    n = frames_for(lift_t + count * period + lower_t, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps
    meet = np.array([0.0, rng.uniform(0.0, 0.12), rng.uniform(0.28, 0.36)])
    open_w = rng.uniform(0.16, 0.24) * person.amplitude
    up = smootherstep(t / lift_t) * smootherstep((t[-1] - t) / lower_t)
    # the hands meet at the end of each period: separation 1 -> 0 count times
    phase = np.clip((t - lift_t) / period, 0.0, count)
    sep = np.where(t < lift_t, 1.0, 0.5 + 0.5 * np.cos(2 * np.pi * (phase - 0.5) + np.pi))
    sep = np.where(phase >= count, 1.0, sep)
    sep = np.clip(sep, 0.0, 1.0)
    for side in (LEFT, RIGHT):
        target = meet + np.array([SIDE_SIGN[side] * (0.03 + open_w * 1.0), 0.0, -0.02])
        close = meet + np.array([SIDE_SIGN[side] * 0.03, 0.0, 0.0])
        wrist_c = close + (target - close) * sep[:, None] - shoulder_in_chest(side)
        pole = np.broadcast_to(np.array([SIDE_SIGN[side] * 0.6, -1.0, -0.2]), (n, 3))
        w = up[:, None]
        pose.wrist[:, side] = (1 - w) * pose.wrist[:, side] + w * wrist_c
        pose.elbow_pole[:, side] = (1 - w) * pose.elbow_pole[:, side] + w * pole
    return part


def punch(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    count = action["count"]
    side = LEFT if action["side"] == "left" else RIGHT
    guard_t = rng.uniform(0.4, 0.55) * person.tempo
    period = rng.uniform(0.5, 0.65) * person.tempo
    lower_t = rng.uniform(0.35, 0.5) * person.tempo
    n = frames_for(guard_t + count * period + lower_t, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps
    up = smootherstep(t / guard_t) * smootherstep((t[-1] - t) / lower_t)
    # extension profile per punch: fast out (0.12 s), brief hold, slower back
    local = np.clip((t - guard_t) / period, 0.0, count)
    frac = (local - np.floor(local)) * period
    frac = np.where(local >= count, period, frac)
    out_t = 0.12 * person.tempo
    ext = np.where(
        frac < out_t, smootherstep(frac / out_t), 1.0 - smootherstep((frac - out_t - 0.06) / (period - out_t - 0.12))
    )
    ext = np.where((t < guard_t) | (local >= count), 0.0, ext)
    height = rng.uniform(-0.05, 0.08)
    for s in (LEFT, RIGHT):
        shoulder = shoulder_in_chest(s)
        guard = np.array([SIDE_SIGN[s] * 0.08, 0.2, 0.22]) - shoulder
        strike = np.array([SIDE_SIGN[s] * 0.04, 0.12 + height, 0.56]) - shoulder
        target = guard + (strike - guard) * (ext[:, None] if s == side else 0.0)
        pole = np.broadcast_to(np.array([SIDE_SIGN[s] * 0.8, -1.0, -0.3]), (n, 3))
        w = up[:, None]
        pose.wrist[:, s] = (1 - w) * pose.wrist[:, s] + w * target
        pose.elbow_pole[:, s] = (1 - w) * pose.elbow_pole[:, s] + w * pole
    # the punching shoulder drives forward: the chest turns away from the punching side
    pose.spine[:, 2] += -SIDE_SIGN[side] * 0.35 * ext * person.amplitude
    pose.yaw = pose.yaw - SIDE_SIGN[side] * 0.08 * ext
    pose.spine[:, 0] += 0.06 * up
    forward, _ = heading_vectors(pose.yaw)
    pose.pelvis += forward * (0.02 * ext)[:, None]
    pose.head[:, 1] += 0.05 * up
    return part


def bow(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    count = action["count"]
    deep = action["depth"] == "deep"
    period = (rng.uniform(1.8, 2.1) if deep else rng.uniform(1.3, 1.6)) * person.tempo
    n = frames_for(0.25 * person.tempo + count * period, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps - 0.15 * person.tempo
    local = np.clip(t / period, 0.0, count)
    frac = local - np.floor(local)
    frac = np.where(local >= count, 0.0, frac)
    down = np.where(
        frac < 0.35, smootherstep(frac / 0.35), np.where(frac < 0.6, 1.0, 1.0 - smootherstep((frac - 0.6) / 0.35))
    )
    down = np.where(t < 0, 0.0, down)
    spine = (rng.uniform(0.7, 0.95) if deep else rng.uniform(0.3, 0.45)) * person.amplitude
    hips = rng.uniform(0.35, 0.5) if deep else rng.uniform(0.1, 0.2)
    pose.spine[:, 0] += spine * down
    pose.pitch = pose.pitch + hips * down
    forward, _ = heading_vectors(pose.yaw)
    pose.pelvis -= forward * ((0.1 if deep else 0.035) * down)[:, None]
    pose.head[:, 1] += 0.25 * down
    chest_pitch = pose.pitch + pose.spine[:, 0]
    arms_along = rng.random() < 0.5
    for side in (LEFT, RIGHT):
        flex = np.full(n, 0.04) + (0.1 * chest_pitch if arms_along else 0.85 * chest_pitch)
        wrist, pole = arm_from_angles(
            flex,
            np.full(n, person.arm_abduction * (0.5 if arms_along else 1.0)),
            np.full(n, person.elbow_rest),
            FORWARD,
            side,
        )
        pose.wrist[:, side], pose.elbow_pole[:, side] = wrist, pole
    return part


def look_around(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    sign = 1.0 if action["first"] == "left" else -1.0
    seg = rng.uniform(0.65, 0.8) * person.tempo
    n = frames_for(0.2 * person.tempo + 4 * seg, fps)
    part = _base(n, state, person, rng, fps)
    pose = part.pose
    t = np.arange(n) / fps
    a = rng.uniform(0.9, 1.2) * person.amplitude
    b = rng.uniform(0.9, 1.2) * person.amplitude
    start = 0.1 * person.tempo
    keys_t = [
        start * fps,
        (start + seg) * fps,
        (start + 1.5 * seg) * fps,
        (start + 2.5 * seg) * fps,
        (start + 3.0 * seg) * fps,
        (start + 3.9 * seg) * fps,
    ]
    yaw = keyframes(n, keys_t, [0.0, sign * a, sign * a, -sign * b, -sign * b, 0.0])
    pose.head[:, 0] += 0.72 * yaw
    pose.spine[:, 2] += 0.28 * yaw
    pose.head[:, 1] += rng.uniform(-0.1, 0.15) * np.abs(np.sin(np.pi * t / t[-1]))
    return part


GESTURES = {
    "stand": stand,
    "wave": wave,
    "raise_arms": raise_arms,
    "stretch": stretch,
    "clap": clap,
    "punch": punch,
    "bow": bow,
    "look_around": look_around,
}
