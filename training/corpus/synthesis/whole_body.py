"""Whole-body actions: jumps (crouch, push, ballistic flight, landing), squats and crouches,
sitting down on the floor and standing up, and kicks on one planted leg."""

from __future__ import annotations

import numpy as np

from backend.motion.skeleton import T2M
from training.corpus.actions import Action
from training.corpus.synthesis.base import (
    GRAVITY,
    Part,
    Person,
    State,
    frames_for,
    gaussian_smooth,
    idle_motion,
    keyframes,
    neutral_pose,
    smootherstep,
    standing_pelvis_height,
)
from training.corpus.synthesis.gestures import FORWARD
from training.corpus.synthesis.kinematics import (
    ANKLE_SOLE,
    FOOT_PITCH_FLAT,
    LEFT,
    RIGHT,
    TOE_SOLE,
    arm_from_angles,
    heading_vectors,
)


def _hermite(y0: float, y1: float, v0: float, v1: float, n: int, duration: float) -> np.ndarray:
    """(n,) cubic Hermite samples at n evenly spaced times in (0, duration] (the start excluded)."""
    s = np.arange(1, n + 1) / n
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * y0 + h10 * duration * v0 + h01 * y1 + h11 * duration * v1


def _set_arms(pose, person, flex, abd, elbow, hint=FORWARD):
    for side in (LEFT, RIGHT):
        wrist, pole = arm_from_angles(flex, abd, elbow, hint, side)
        pose.wrist[:, side], pose.elbow_pole[:, side] = wrist, pole


def jump(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    """`count` jumps in place or forward with both feet."""
    count = action["count"]
    forward_jump = action["direction"] == "forward"
    dt = 1.0 / fps
    stand_h = standing_pelvis_height(
        state.centre[None] - 0.01 * heading_vectors(np.array([state.yaw]))[0],
        np.array([state.yaw]),
        state.ankles[None],
        person.knee_ease,
    )[0]
    ext_h = standing_pelvis_height(
        state.centre[None] - 0.01 * heading_vectors(np.array([state.yaw]))[0],
        np.array([state.yaw]),
        state.ankles[None],
        0.995,
    )[0]
    forward, _ = heading_vectors(np.array([state.yaw]))
    forward = forward[0]
    ys, xs, flight_mask, arm_flex = [], [], [], []
    y, shift = stand_h, 0.0

    def ground(values, arms):
        nonlocal y
        ys.extend(values)
        xs.extend([shift] * len(values))
        flight_mask.extend([False] * len(values))
        arm_flex.extend(arms)
        y = values[-1]

    # settle, then the first crouch
    settle = frames_for(rng.uniform(0.1, 0.2) * person.tempo, fps, 1)
    ground([stand_h] * settle, [0.04] * settle)
    depth = rng.uniform(0.14, 0.24) * person.amplitude
    apex = rng.uniform(0.1, 0.22) * person.amplitude if not forward_jump else rng.uniform(0.12, 0.2)
    down_n = frames_for(rng.uniform(0.3, 0.42) * person.tempo, fps)
    c = _hermite(y, stand_h - depth, 0.0, 0.0, down_n, down_n * dt)
    ground(list(c), list(np.linspace(0.04, -0.8, down_n)))
    takeoff_frames, landing_frames = [], []
    for j in range(count):
        flight_t = 2.0 * np.sqrt(2.0 * apex / GRAVITY)
        flight_n = max(2, int(round(flight_t * fps)))
        flight_t = flight_n * dt
        vy = 0.5 * GRAVITY * flight_t
        push_n = frames_for(rng.uniform(0.14, 0.2) * person.tempo, fps)
        push = _hermite(y, ext_h, 0.0, vy * 0.6, push_n, push_n * dt)
        ground(list(push), list(np.linspace(-0.7, 1.3, push_n)))
        takeoff_frames.append(len(ys))
        distance = rng.uniform(0.45, 0.85) * person.step_scale if forward_jump else rng.uniform(-0.03, 0.03)
        start_shift = shift
        for f in range(1, flight_n):
            tau = f * dt
            ys.append(ext_h + vy * tau - 0.5 * GRAVITY * tau**2)
            xs.append(start_shift + distance * tau / flight_t)
            flight_mask.append(True)
            arm_flex.append(1.3 - 0.6 * tau / flight_t)
        shift = start_shift + distance
        landing_frames.append(len(ys))
        y = ext_h
        land_depth = rng.uniform(0.1, 0.2) * person.amplitude
        absorb_n = frames_for(rng.uniform(0.16, 0.24) * person.tempo, fps)
        absorb = _hermite(ext_h, stand_h - land_depth, -vy * 0.5, 0.0, absorb_n, absorb_n * dt)
        ys.append(ext_h)
        xs.append(shift)
        flight_mask.append(False)
        arm_flex.append(0.8)
        ground(list(absorb), list(np.linspace(0.8, -0.6 if j < count - 1 else 0.3, absorb_n)))
    recover_n = frames_for(rng.uniform(0.35, 0.5) * person.tempo, fps)
    ground(list(_hermite(y, stand_h, 0.0, 0.0, recover_n, recover_n * dt)), list(np.linspace(0.3, 0.04, recover_n)))
    tail = frames_for(0.15 * person.tempo, fps, 1)
    ground([stand_h] * tail, [0.04] * tail)

    n = len(ys)
    ys, xs, flight = np.asarray(ys), np.asarray(xs), np.asarray(flight_mask)
    pose = neutral_pose(n, state, person)
    pose.pelvis = pose.pelvis + xs[:, None] * forward
    pose.pelvis[:, 1] = ys
    # feet: planted on the ground, carried by the body in the air (tucked up a little)
    edges = np.flatnonzero(np.diff(flight.astype(int)) != 0) + 1
    bounds = np.concatenate([[0], edges, [n]])
    contact_list = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if not flight[a]:
            contact_list.append((int(a), int(b)))
    for side in (LEFT, RIGHT):
        base = state.ankles[side]
        for a, b in contact_list:
            pose.ankle[a:b, side] = base + xs[a] * forward
        for k0 in takeoff_frames:
            k1 = landing_frames[takeoff_frames.index(k0)]
            start_rel = pose.ankle[k0 - 1, side] - pose.pelvis[k0 - 1]
            end_rel = (base + xs[k1] * forward) - pose.pelvis[k1]
            span = np.arange(k0, k1)
            u = (span - (k0 - 1)) / (k1 - (k0 - 1))
            rel = start_rel + (end_rel - start_rel) * u[:, None]
            rel[:, 1] += rng.uniform(0.05, 0.12) * np.sin(np.pi * u)
            pose.ankle[span, side] = pose.pelvis[span] + rel
            pose.foot_pitch[span, side] = FOOT_PITCH_FLAT + 0.6 * np.sin(np.pi * u) ** 0.5
            toe_y = pose.ankle[span, side, 1] - T2M.bone_lengths[10 if side == LEFT else 11] * np.sin(
                pose.foot_pitch[span, side]
            )
            pose.ankle[span, side, 1] += np.maximum(TOE_SOLE - toe_y, 0.0)
            pose.ankle[span, side, 1] = np.maximum(pose.ankle[span, side, 1], ANKLE_SOLE)
    crouch = np.clip((stand_h - ys) / 0.25, 0.0, 1.0)
    pose.pitch = pose.pitch + 0.45 * crouch
    pose.spine[:, 0] += 0.15 * crouch
    pose.head[:, 1] -= 0.3 * crouch
    # the arms swing back in the crouch and up through the push; smoothing keeps the swing at
    # human wrist speeds
    flex = gaussian_smooth(np.asarray(arm_flex), 0.08 * fps)
    _set_arms(
        pose, person, flex + 0.3 * crouch, np.full(n, person.arm_abduction + 0.1), np.full(n, person.elbow_rest + 0.2)
    )
    end_ankles = state.ankles + shift * forward
    end_ankles[:, 1] = ANKLE_SOLE
    part = Part(
        pose=pose,
        contacts=(list(contact_list), list(contact_list)),
        end=State(end_ankles, state.foot_yaw.copy(), state.yaw),
    )
    part.meta["keep_height"] = flight
    return part


def squat(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    count = action["count"]
    crouch = action["style"] == "crouch"
    down = rng.uniform(0.6, 0.8) * person.tempo
    hold = rng.uniform(0.15, 0.35) * person.tempo
    up = rng.uniform(0.6, 0.8) * person.tempo
    rest = rng.uniform(0.05, 0.15) * person.tempo
    if crouch:
        down, hold, up = down * 1.1, hold * 1.3, up * 1.1
    rep = down + hold + up + rest
    n = frames_for(0.15 * person.tempo + count * rep, fps)
    pose = neutral_pose(n, state, person)
    idle_motion(pose, person, rng, fps, 0.3)
    t = np.arange(n) / fps - 0.1 * person.tempo
    local = np.clip(t / rep, 0.0, count)
    frac = (local - np.floor(local)) * rep
    frac = np.where(local >= count, rep, frac)
    w = np.where(
        frac < down,
        smootherstep(frac / down),
        np.where(frac < down + hold, 1.0, 1.0 - smootherstep((frac - down - hold) / up)),
    )
    w = np.where(t < 0, 0.0, w)
    drop = (rng.uniform(0.42, 0.5) if crouch else rng.uniform(0.32, 0.42)) * person.amplitude
    back = rng.uniform(0.04, 0.08) if crouch else rng.uniform(0.08, 0.13)
    forward, _ = heading_vectors(pose.yaw)
    pose.pelvis = pose.pelvis - forward * (back * w)[:, None]
    pose.pelvis[:, 1] -= drop * w
    pose.pitch = pose.pitch + (0.55 if crouch else 0.5) * w
    pose.spine[:, 0] += (0.45 if crouch else -0.12) * w
    pose.head[:, 1] -= (0.5 if crouch else 0.25) * w
    pose.knee_pole[:, :, 1] += 0.3
    chest = pose.pitch + pose.spine[:, 0]
    if crouch:
        flex = 0.04 + (0.85 * chest + 0.5) * w
        elbow = person.elbow_rest + 0.3 * w
    else:
        flex = 0.04 + (rng.uniform(1.35, 1.6) - 0.04) * w
        elbow = person.elbow_rest * (1 - w) + 0.05 * w
    _set_arms(pose, person, flex, np.full(n, person.arm_abduction), elbow)
    return Part(pose=pose, contacts=([(0, n)], [(0, n)]), end=state)


def sit(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    """Sit down on the floor (feet stay planted, knees up) and stand up again."""
    down = rng.uniform(1.9, 2.3) * person.tempo
    hold = action["hold"] * person.tempo
    up = rng.uniform(2.0, 2.4) * person.tempo
    n = frames_for(down + hold + up, fps)
    pose = neutral_pose(n, state, person)
    idle_motion(pose, person, rng, fps, 0.3)
    stand_h = pose.pelvis[0, 1]
    seat_h = rng.uniform(0.17, 0.21)
    seat_back = rng.uniform(0.42, 0.52)
    k = np.array([0.0, 0.45 * down, down, down + hold, down + hold + 0.55 * up, down + hold + up]) * fps
    height = keyframes(n, list(k), [stand_h, stand_h - 0.42, seat_h, seat_h, stand_h - 0.42, stand_h])
    back = keyframes(n, list(k), [0.0, 0.12, seat_back, seat_back, 0.12, 0.0])
    pitch = keyframes(n, list(k), [0.0, 0.6, -0.2, -0.15, 0.75, 0.0])
    spine = keyframes(n, list(k), [0.0, 0.25, 0.35, 0.3, 0.3, 0.0])
    arm = keyframes(n, list(k), [0.04, 0.9, -0.5, -0.45, 1.2, 0.04])
    forward, _ = heading_vectors(pose.yaw)
    pose.pelvis = pose.pelvis - forward * back[:, None]
    pose.pelvis[:, 1] = height
    pose.pitch = pose.pitch + pitch
    pose.spine[:, 0] += spine
    pose.head[:, 1] -= 0.5 * (pitch + spine) * 0.6
    seated = np.clip((stand_h - height) / (stand_h - seat_h), 0.0, 1.0)
    pose.knee_pole[:, :, 1] += 1.5 * seated[:, None]
    abd = person.arm_abduction + 0.25 * seated
    _set_arms(pose, person, arm, abd, np.full(n, person.elbow_rest))
    return Part(pose=pose, contacts=([(0, n)], [(0, n)]), end=state)


def kick(action: Action, state: State, person: Person, fps: float, rng: np.random.Generator) -> Part:
    """`count` front kicks with one leg while standing on the other."""
    side = LEFT if action["side"] == "left" else RIGHT
    support = 1 - side
    count = action["count"]
    shift_t = rng.uniform(0.3, 0.4) * person.tempo
    chamber_t = rng.uniform(0.18, 0.25) * person.tempo
    extend_t = rng.uniform(0.12, 0.18) * person.tempo
    retract_t = rng.uniform(0.18, 0.25) * person.tempo
    down_t = rng.uniform(0.2, 0.3) * person.tempo
    gap_t = rng.uniform(0.15, 0.25) * person.tempo
    back_t = rng.uniform(0.3, 0.4) * person.tempo
    one = chamber_t + extend_t + retract_t + down_t
    n = frames_for(shift_t + count * one + (count - 1) * gap_t + back_t, fps)
    pose = neutral_pose(n, state, person)
    idle_motion(pose, person, rng, fps, 0.2)
    forward, left = heading_vectors(pose.yaw)
    fwd0 = forward[0]
    home = state.ankles[side]
    height = rng.uniform(0.45, 0.8) * person.amplitude
    reach = rng.uniform(0.5, 0.65)
    times = [0.0]
    values = [home]
    lift = np.zeros(n, dtype=bool)
    t = shift_t
    kick_weight = []
    contacts_kick = []
    start_plant = 0
    for c in range(count):
        t0 = t
        keys = [
            (t0, home),
            (t0 + chamber_t, home + fwd0 * 0.18 + np.array([0, 0.38, 0])),
            (t0 + chamber_t + extend_t, home + fwd0 * reach + np.array([0, height, 0])),
            (t0 + chamber_t + extend_t + retract_t, home + fwd0 * 0.15 + np.array([0, 0.35, 0])),
            (t0 + one, home),
        ]
        for tk, vk in keys:
            times.append(tk)
            values.append(vk)
        f0, f1 = int(round(t0 * fps)), min(int(round((t0 + one) * fps)), n - 1)
        lift[f0 + 1 : f1] = True
        contacts_kick.append((start_plant, f0 + 1))
        start_plant = f1
        kick_weight.append((t0, t0 + chamber_t + extend_t, t0 + one))
        t = t0 + one + gap_t
    contacts_kick.append((start_plant, n))
    times.append(n / fps)
    values.append(home)
    ankle = keyframes(n, list(np.asarray(times) * fps), values)
    ankle[~lift] = home
    pose.ankle[:, side] = ankle
    ext = np.zeros(n)
    tt = np.arange(n) / fps
    for t0, tpeak, t1 in kick_weight:
        ext = np.maximum(
            ext,
            np.where(tt < tpeak, smootherstep((tt - t0) / (tpeak - t0)), 1 - smootherstep((tt - tpeak) / (t1 - tpeak))),
        )
    ext = np.where(lift, ext, 0.0)
    pose.foot_pitch[:, side] = FOOT_PITCH_FLAT + 0.7 * ext
    toe_y = pose.ankle[:, side, 1] - T2M.bone_lengths[10 if side == LEFT else 11] * np.sin(pose.foot_pitch[:, side])
    pose.ankle[:, side, 1] += np.where(lift, np.maximum(TOE_SOLE - toe_y, 0.0), 0.0)
    pose.knee_pole[:, side] = np.stack([fwd0] * n) + np.array([0, 0.6, 0])
    # weight over the supporting foot for the whole kick
    on_one = keyframes(n, [0.0, shift_t * fps, (n / fps - back_t) * fps, n], [0.0, 1.0, 1.0, 0.0])
    toward = state.ankles[support] - state.centre
    toward[1] = 0.0
    pose.pelvis += (rng.uniform(0.65, 0.85) * toward)[None] * on_one[:, None]
    pose.pitch = pose.pitch - 0.2 * ext
    pose.spine[:, 0] -= 0.05 * ext
    pose.pelvis[:, 1] = standing_pelvis_height(
        pose.pelvis, pose.yaw, np.stack([pose.ankle[:, support]] * 2, 1), person.knee_ease, pose.pitch
    )
    for s in (LEFT, RIGHT):
        swing = (-0.5 if s == side else 0.7) * ext
        wrist, pole = arm_from_angles(
            0.04 + swing + 0.2 * on_one,
            person.arm_abduction + 0.35 * on_one,
            person.elbow_rest + 0.4 * on_one,
            FORWARD,
            s,
        )
        pose.wrist[:, s], pose.elbow_pole[:, s] = wrist, pole
    contacts = [None, None]
    contacts[support] = [(0, n)]
    contacts[side] = [(a, b) for a, b in contacts_kick if b > a]
    return Part(pose=pose, contacts=(contacts[0], contacts[1]), end=state)


WHOLE_BODY = {"jump": jump, "squat": squat, "sit": sit, "kick": kick}
