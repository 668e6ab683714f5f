"""Shared pieces of the per-family generators: the performer's traits, the standing state passed
from one action to the next, a neutral standing pose, and small curve helpers.

A generator is `generate(action, state, person, fps, rng) -> Part`: the frames of one action,
its planted-foot intervals (local frames, half-open) and the state it ends in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from backend.motion.skeleton import T2M
from training.corpus.synthesis.kinematics import (
    ANKLE_SOLE,
    FOOT_PITCH_FLAT,
    HIP,
    LEFT,
    NEUTRAL_DIRECTIONS,
    RIGHT,
    Pose,
    arm_from_angles,
    heading_vectors,
    rot_x,
    rot_y,
    rot_z,
)

GRAVITY = 9.81
LEG_LENGTH = tuple(T2M.bone_lengths[k] + T2M.bone_lengths[a] for k, a in ((4, 7), (5, 8)))


@dataclass(frozen=True)
class Person:
    """Per-clip traits that make performers differ."""

    tempo: float  # multiplies every duration
    stance_half_width: float  # lateral ankle offset from the body centre (m)
    toe_out: float  # outward foot yaw (rad)
    knee_ease: float  # standing leg extension as a fraction of full reach
    lean: float  # habitual forward lean of the pelvis (rad)
    arm_swing: float  # gain on the arm swing of gaits
    arm_abduction: float  # how far the hanging arms sit out from the body (rad)
    elbow_rest: float  # elbow flexion of the hanging arms (rad)
    head_pitch: float  # habitual head pitch (rad)
    amplitude: float  # scales gesture amplitudes
    bob: float  # scales the vertical bob of gaits
    step_scale: float  # scales step lengths


def sample_person(rng: np.random.Generator, tempo_jitter: float) -> Person:

    def u(lo, hi):
        return float(rng.uniform(lo, hi))

    return Person(
        tempo=u(1.0 - tempo_jitter, 1.0 + tempo_jitter),
        stance_half_width=u(0.085, 0.12),
        toe_out=u(0.05, 0.22),
        knee_ease=u(0.965, 0.985),
        lean=u(-0.01, 0.07),
        arm_swing=u(0.75, 1.25),
        arm_abduction=u(0.07, 0.17),
        elbow_rest=u(0.12, 0.35),
        head_pitch=u(-0.08, 0.12),
        amplitude=u(0.85, 1.15),
        bob=u(0.8, 1.2),
        step_scale=u(0.93, 1.07),
    )


@dataclass
class State:
    """Where the performer stands between actions: feet planted flat, body facing `yaw`."""

    ankles: np.ndarray  # (2, 3) planted ankle positions (left, right)
    foot_yaw: np.ndarray  # (2,)
    yaw: float

    @property
    def centre(self) -> np.ndarray:
        c = self.ankles.mean(0)
        c[1] = 0.0
        return c

    @classmethod
    def initial(cls, person: Person) -> "State":
        w = person.stance_half_width
        ankles = np.array([[w, ANKLE_SOLE, 0.0], [-w, ANKLE_SOLE, 0.0]])
        return cls(ankles=ankles, foot_yaw=np.array([person.toe_out, -person.toe_out]), yaw=0.0)


@dataclass
class Part:
    """The frames of one action."""

    pose: Pose
    contacts: tuple[list[tuple[int, int]], list[tuple[int, int]]]  # (left, right) half-open
    end: State
    # frames whose pelvis height the leg-reach fit may lower (all, unless a generator needs
    # exact ballistic heights)
    meta: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return self.pose.frames


def frames_for(seconds: float, fps: float, minimum: int = 2) -> int:
    return max(minimum, int(round(seconds * fps)))


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C1 ease from 0 to 1 for x in [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def envelope(n: int, rise: int, fall: int) -> np.ndarray:
    """(n,) 0 -> 1 over `rise` frames, 1, then 1 -> 0 over the last `fall` frames."""
    t = np.arange(n, dtype=np.float64)
    up = smootherstep(t / max(rise, 1))
    down = smootherstep((n - 1 - t) / max(fall, 1))
    return np.minimum(up, down)


def keyframes(n: int, times: list[float], values: list, ease=smootherstep) -> np.ndarray:
    """(n, ...) piecewise eased interpolation through (frame time, value) keys; held outside."""
    values = np.asarray(values, dtype=np.float64)
    t = np.arange(n, dtype=np.float64)
    out = np.empty((n,) + values.shape[1:])
    out[:] = values[0]
    for (t0, t1), (v0, v1) in zip(zip(times[:-1], times[1:]), zip(values[:-1], values[1:])):
        if t1 <= t0:
            continue
        mask = t >= t0
        w = ease((t[mask] - t0) / (t1 - t0))
        out[mask] = v0 + (v1 - v0) * w.reshape((-1,) + (1,) * (values.ndim - 1))
    return out


def gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge padding; sigma in frames."""
    if sigma <= 0 or x.shape[0] < 3:
        return x
    radius = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    pad = [(radius, radius)] + [(0, 0)] * (x.ndim - 1)
    xp = np.pad(x, pad, mode="edge")
    flat = xp.reshape(xp.shape[0], -1)
    out = np.stack([np.convolve(flat[:, i], k, mode="valid") for i in range(flat.shape[1])], -1)
    return out.reshape(x.shape)


def neutral_arm(person: Person, n: int, side: int, extra_flexion=0.0):
    """(wrist (n, 3), pole (n, 3)) of a relaxed hanging arm (extra_flexion compensates for a
    pitched chest so that the arm keeps hanging vertically)."""
    flex = np.zeros(n) + 0.04 + extra_flexion
    return arm_from_angles(
        flex, np.full(n, person.arm_abduction), np.full(n, person.elbow_rest), np.array([0.0, 0.0, 1.0]), side
    )


def standing_pelvis_height(
    pelvis_xz: np.ndarray,
    yaw: np.ndarray,
    ankles: np.ndarray,
    extension: float,
    pitch: np.ndarray | None = None,
    roll: np.ndarray | None = None,
    per_leg: bool = False,
) -> np.ndarray:
    """(T,) highest pelvis at which both legs reach ankles (T, 2, 3) at `extension` x their full
    length, for a pelvis at pelvis_xz (T, 3) (y ignored) with the given yaw, pitch and roll;
    with per_leg, (T, 2) the highest for each leg."""
    t = pelvis_xz.shape[0]
    pitch = np.zeros(t) if pitch is None else pitch
    roll = np.zeros(t) if roll is None else roll
    rotation = rot_y(yaw) @ rot_x(pitch) @ rot_z(roll)
    heights = np.zeros((t, 2))
    for side in (LEFT, RIGHT):
        offset = np.einsum("tij,j->ti", rotation, NEUTRAL_DIRECTIONS[HIP[side]] * T2M.bone_lengths[HIP[side]])
        hip_xz = pelvis_xz + offset
        horizontal = np.hypot(hip_xz[:, 0] - ankles[:, side, 0], hip_xz[:, 2] - ankles[:, side, 2])
        reach = extension * LEG_LENGTH[side]
        heights[:, side] = ankles[:, side, 1] + np.sqrt(np.maximum(reach**2 - horizontal**2, 0.0)) - offset[:, 1]
    return heights if per_leg else heights.min(1)


def neutral_pose(n: int, state: State, person: Person) -> Pose:
    """n frames of quiet standing on the state's planted feet."""
    ankles = np.broadcast_to(state.ankles, (n, 2, 3)).copy()
    yaw = np.full(n, state.yaw)
    forward, _ = heading_vectors(yaw)
    pelvis = np.broadcast_to(state.centre, (n, 3)).copy() - 0.01 * forward
    pitch = np.full(n, person.lean)
    pelvis[:, 1] = standing_pelvis_height(pelvis, yaw, ankles, person.knee_ease, pitch)
    wrist = np.zeros((n, 2, 3))
    pole = np.zeros((n, 2, 3))
    for side in (LEFT, RIGHT):
        wrist[:, side], pole[:, side] = neutral_arm(person, n, side, extra_flexion=person.lean)
    foot_yaw = np.broadcast_to(state.foot_yaw, (n, 2)).copy()
    knee_pole = np.stack([np.sin(foot_yaw), np.zeros_like(foot_yaw), np.cos(foot_yaw)], -1)
    return Pose(
        pelvis=pelvis,
        yaw=yaw,
        pitch=pitch,
        roll=np.zeros(n),
        spine=np.zeros((n, 3)) + np.array([0.02, 0.0, 0.0]),
        head=np.tile([0.0, person.head_pitch], (n, 1)),
        shrug=np.zeros((n, 2)),
        wrist=wrist,
        elbow_pole=pole,
        ankle=ankles,
        foot_yaw=foot_yaw,
        foot_pitch=np.full((n, 2), FOOT_PITCH_FLAT),
        knee_pole=knee_pole,
    )


def idle_motion(pose: Pose, person: Person, rng: np.random.Generator, fps: float, amount: float = 1.0) -> None:
    """Add quiet-standing life in place: a slow lateral weight shift, breathing, small head moves."""
    n = pose.frames
    t = np.arange(n) / fps
    _, left = heading_vectors(pose.yaw)
    shift = (
        amount * rng.uniform(0.008, 0.02) * np.sin(2 * np.pi * rng.uniform(0.15, 0.3) * t + rng.uniform(0, 2 * np.pi))
    )
    pose.pelvis += left * shift[:, None]
    pose.roll += -shift * 0.6
    pose.spine[:, 0] += amount * 0.015 * np.sin(2 * np.pi * rng.uniform(0.22, 0.32) * t + rng.uniform(0, 2 * np.pi))
    pose.head[:, 0] += (
        amount * rng.uniform(0.02, 0.08) * np.sin(2 * np.pi * rng.uniform(0.1, 0.2) * t + rng.uniform(0, 2 * np.pi))
    )
    pose.head[:, 1] += amount * 0.02 * np.sin(2 * np.pi * rng.uniform(0.1, 0.25) * t + rng.uniform(0, 2 * np.pi))


def still_part(n: int, state: State, person: Person, rng: np.random.Generator, fps: float, amount: float = 1.0) -> Part:
    """n frames of idle standing on the state's feet (both feet planted throughout)."""
    pose = neutral_pose(n, state, person)
    idle_motion(pose, person, rng, fps, amount)
    return Part(pose=pose, contacts=([(0, n)], [(0, n)]), end=state)
