"""Random but plausible joint motions for tests and benchmarks of the motion math.

Forward kinematics of the skeleton's rest pose with smooth random joint rotations (sums of a few
sinusoids per axis), a smoothly turning heading and a root that travels along it with a small vertical
bob. Rotations are per joint (a joint's rotation moves all its children), so bone lengths and the
shapes of multi-child joints stay rigid.
"""

from __future__ import annotations

import numpy as np

from backend.motion import quaternion as quat
from backend.motion.skeleton import Skeleton, get_skeleton


def _smooth_signal(
    rng: np.random.Generator, num_frames: int, fps: float, shape: tuple[int, ...], amplitude: float
) -> np.ndarray:
    """(num_frames, *shape) sum of three random sinusoids of 0.1-1.5 Hz, peak about `amplitude`."""
    t = np.arange(num_frames) / fps
    signal = np.zeros((num_frames,) + shape)
    for _ in range(3):
        frequency = rng.uniform(0.1, 1.5, size=shape)
        phase = rng.uniform(0, 2 * np.pi, size=shape)
        weight = rng.uniform(-1, 1, size=shape)
        signal += weight * np.sin(2 * np.pi * frequency * t.reshape((-1,) + (1,) * len(shape)) + phase)
    return signal * amplitude / 3.0


def random_motion(
    skeleton: str | Skeleton = "t2m",
    num_frames: int = 60,
    seed: int = 0,
    joint_amplitude: float = 0.35,
    max_turn: float = np.pi / 2,
    speed: float = 1.0,
) -> np.ndarray:
    """(num_frames, J, 3) global joint positions (Y-up, skeleton units) of a random smooth motion.

    joint_amplitude: peak local rotation in radians; max_turn: peak heading change from the start;
    speed: root travel speed in metres per second (scaled to the skeleton's unit).
    """
    skel = get_skeleton(skeleton)
    rng = np.random.default_rng(seed)
    fps = skel.fps
    unit = skel.unit_scale
    offsets = skel.offsets
    num_joints = skel.num_joints

    local = quat.axis_angle_to_quaternion(_smooth_signal(rng, num_frames, fps, (num_joints, 3), joint_amplitude))
    heading0 = rng.uniform(-np.pi, np.pi)
    heading = heading0 + np.clip(_smooth_signal(rng, num_frames, fps, (), max_turn), -max_turn, max_turn)
    root_rotation = quat.y_rotation(heading)
    local[:, 0] = quat.qmul(root_rotation, local[:, 0])

    # the root travels along its heading at `speed`, bobbing by 2 cm
    forward = np.stack([np.sin(heading), np.zeros_like(heading), np.cos(heading)], axis=-1)
    root = np.cumsum(forward * speed * unit / fps, axis=0)
    root += rng.uniform(-2, 2, size=3) * unit * np.array([1.0, 0.0, 1.0])
    rest = skel.rest_joints()
    leg = -rest[:, 1].min()
    root[:, 1] = leg * 0.97 + 0.02 * unit * np.sin(np.arange(num_frames) / fps * 2 * np.pi * 1.7)

    global_rotation = np.zeros_like(local)
    joints = np.zeros((num_frames, num_joints, 3))
    for joint, parent in enumerate(skel.parents):
        if parent < 0:
            global_rotation[:, joint] = local[:, joint]
            joints[:, joint] = root
        else:
            global_rotation[:, joint] = quat.qmul(global_rotation[:, parent], local[:, joint])
            joints[:, joint] = joints[:, parent] + quat.qrot(global_rotation[:, parent], offsets[joint])
    return joints
