"""Synthetic walks for the skeleton-fit and foot-lock tests.

`walk` is forward kinematics of the t2m skeleton with sinusoidal joint angles (hips swing, knees
bend more in swing, arms swing against the legs), its root moved so that the stance foot stays
planted (horizontally exactly; it lifts by a few cm just before it leaves, as a heel does);
`slide` and `stretch` then add the two defects of generated motion: a planted foot that skates, and
bone lengths that vary from frame to frame. `stand` is a person standing, optionally floating up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backend.motion import quaternion as quat
from backend.motion.features import forward_kinematics
from backend.motion.skeleton import T2M

FPS = T2M.fps
FOOT_HEIGHT = 0.04  # the planted ankle and toe (a flat foot) sit this high above the floor


@dataclass(frozen=True)
class Walk:
    joints: np.ndarray  # (T, 22, 3)
    stance: np.ndarray  # (T, 2) bool: left / right foot planted
    contacts: np.ndarray  # (T-1, 4) HumanML3D channels: left ankle, left toe, right ankle, right toe


def _rot_x(angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    return quat.axis_angle_to_quaternion(np.stack([angle, np.zeros_like(angle), np.zeros_like(angle)], axis=-1))


def walk(
    num_frames: int = 120,
    stride_hz: float = 0.9,
    hip_swing: float = 0.3,
    stance_knee: float = 0.1,
    swing_knee: float = 0.9,
    arm_swing: float = 0.25,
    heading: float = 0.0,
) -> Walk:
    phase = 2 * np.pi * stride_hz * np.arange(num_frames) / FPS
    hip = {"L": hip_swing * np.sin(phase), "R": -hip_swing * np.sin(phase)}
    # a leg swings forward while its hip angle grows, and its knee bends extra only then
    # (peaking early in the swing and gone by the landing, so the landing foot does not reach down)
    progress = {
        "L": np.mod(phase + np.pi / 2, 2 * np.pi) / np.pi,
        "R": np.mod(phase + 3 * np.pi / 2, 2 * np.pi) / np.pi,
    }  # 0..1 through the swing, then 1..2
    swing = {s: progress[s] < 1 for s in "LR"}
    bump = {s: np.where(swing[s], np.sin(np.pi * np.minimum(progress[s], 1) ** 0.7) ** 2, 0.0) for s in "LR"}
    knee = {s: stance_knee + swing_knee * bump[s] for s in "LR"}
    local = quat.identity((num_frames, T2M.num_joints))
    for side, (thigh, shin, foot, upper_arm, forearm) in {"L": (4, 7, 10, 18, 20), "R": (5, 8, 11, 19, 21)}.items():
        local[:, thigh] = _rot_x(-hip[side])  # about +X, a negative angle swings the leg forward (+Z)
        local[:, shin] = _rot_x(knee[side])  # the shin folds back
        local[:, foot] = _rot_x(hip[side] - knee[side])  # keeps the foot flat
        local[:, upper_arm] = _rot_x(0.7 * hip[side] / hip_swing * arm_swing)  # against the same-side leg
        local[:, forearm] = _rot_x(np.full(num_frames, -0.35))  # elbows a little bent, forearm forward
    in_place = forward_kinematics(local, np.zeros((num_frames, 3)), T2M)
    stance_ankle = np.where(swing["L"][:, None], in_place[:, 8], in_place[:, 7])
    root = np.zeros((num_frames, 3))
    # the root moves by minus the stance ankle's in-place step: that ankle stays put in the world
    steps = -(stance_ankle[1:] - np.where(swing["L"][1:, None], in_place[:-1, 8], in_place[:-1, 7]))
    root[1:, 2] = np.cumsum(steps[:, 2])
    # the lower ankle at FOOT_HEIGHT: near a switch the landing foot (its knee bent, its thigh forward)
    # reaches lower than the back foot, which then lifts a little, as a heel does before toe-off
    root[:, 1] = FOOT_HEIGHT - np.minimum(in_place[:, 7, 1], in_place[:, 8, 1])
    joints = in_place + root[:, None]
    turn = quat.y_rotation(np.array(heading))
    joints = quat.qrot(turn, joints)
    stance = np.stack([~swing["L"], ~swing["R"]], axis=-1)
    contacts = np.repeat(stance[:-1].astype(np.float64), 2, axis=1)
    return Walk(joints=joints, stance=stance, contacts=contacts)


def slide(joints: np.ndarray, stance: np.ndarray, speed: float = 0.2, direction=(0.6, 0.0, 0.8)) -> np.ndarray:
    """joints with each planted foot (ankle and toe) skating at `speed` m/s along `direction` while it is
    planted, the offset eased back to zero during the following swing; the knee goes half as far, so
    the leg stays a leg (its bone lengths change, as a generated leg's do)."""
    out = np.array(joints, dtype=np.float64)
    direction = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    for f, (knee, ankle, toe) in enumerate(((4, 7, 10), (5, 8, 11))):
        offset = np.zeros(len(joints))
        planted = stance[:, f]
        for t in range(1, len(joints)):
            if planted[t]:
                offset[t] = offset[t - 1] + speed / FPS if planted[t - 1] else 0.0
        # ease out linearly over the swing that follows
        for t in range(1, len(joints)):
            if not planted[t]:
                remaining = np.argmax(planted[t:]) if planted[t:].any() else len(joints) - t
                offset[t] = offset[t - 1] * remaining / (remaining + 1)
        out[:, [ankle, toe]] += offset[:, None, None] * direction
        out[:, knee] += 0.5 * offset[:, None] * direction
    return out


def stretch(joints: np.ndarray, spread: float = 0.05, seed: int = 0, smooth: bool = True) -> np.ndarray:
    """joints with every bone scaled by 1 + noise per frame (std `spread`), directions kept: each bone's
    change carries everything below it, as in generated motion. smooth: the noise varies over ~0.5 s
    (sums of sinusoids) rather than frame to frame."""
    rng = np.random.default_rng(seed)
    num_frames = len(joints)
    if smooth:
        t = np.arange(num_frames)[:, None] / FPS
        count = T2M.num_joints
        waves = [
            np.sin(2 * np.pi * rng.uniform(0.3, 2.0, count) * t + rng.uniform(0, 2 * np.pi, count)) for _ in range(3)
        ]
        noise = sum(waves) / np.sqrt(1.5)  # three unit sinusoids: std 1
    else:
        noise = rng.normal(size=(num_frames, T2M.num_joints))
    scale = 1.0 + spread * noise
    out = np.array(joints, dtype=np.float64)
    for child, parent in enumerate(T2M.parents):
        if parent >= 0:
            out[:, child] = out[:, parent] + scale[:, child, None] * (joints[:, child] - joints[:, parent])
    return out


def stand(num_frames: int = 40, knee: float = 0.3, rise: np.ndarray | None = None) -> np.ndarray:
    """(T, 22, 3) a person standing still, knees bent by `knee` radians, feet flat at FOOT_HEIGHT;
    rise (T,) metres lifts the whole body rigidly (feet and all) frame by frame."""
    local = quat.identity((num_frames, T2M.num_joints))
    for thigh, shin, foot in ((4, 7, 10), (5, 8, 11)):
        local[:, thigh] = _rot_x(np.full(num_frames, -knee / 2))
        local[:, shin] = _rot_x(np.full(num_frames, knee))
        local[:, foot] = _rot_x(np.full(num_frames, -knee / 2))
    joints = forward_kinematics(local, np.zeros((num_frames, 3)), T2M)
    joints[..., 1] += FOOT_HEIGHT - min(joints[0, 7, 1], joints[0, 8, 1])
    if rise is not None:
        joints[..., 1] += np.asarray(rise, dtype=np.float64)[:, None]
    return joints
