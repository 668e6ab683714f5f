"""Reading BVH motion capture: parsing, forward kinematics, units, resampling, SMPL-order joints.

    clip = read_bvh("take.bvh")                      # every joint's world position, metres, Y up
    joints = smpl_joints(clip)                        # (T, 22, 3) at the clip's own rate
    joints = resample(joints, clip.fps, 20.0)         # HumanML3D's rate

Channels may come in any order on any joint; a joint's position channels replace its OFFSET as
its translation from the parent (the common reading: Blender's and the CMU tools' agree on it).
Rotation channels compose in the order they are listed (intrinsic: "Zrotation Xrotation
Yrotation" is R = Rz Rx Ry, applied to the child's offset). Units are found from the leg length
when not given. Mapping onto the 22 joints of HumanML3D's t2m skeleton is by joint name
(`backend.motion.joint_maps`); whether a file's "left" is its subject's left is a property of
the file, not of this reader, and the data converters measure it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from backend.motion.joint_maps import JointMap, find_joint_map

MAX_BVH_BYTES = 512 * 1024 * 1024
_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}
_TYPICAL_LEG_M = 0.85  # hip to ankle of an adult


class BVHError(ValueError):
    """A file that is not a BVH this reader understands, named with the reason."""

    def __init__(self, message: str, path: str | os.PathLike | None = None, line: int | None = None):
        where = "" if path is None else f"{path}" + (f":{line}" if line is not None else "") + ": "
        super().__init__(where + message)


@dataclass(frozen=True)
class BVHClip:
    """World positions of every joint of a BVH file (metres, the file's axes)."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    positions: np.ndarray  # (T, J, 3)
    fps: float
    unit: str  # the unit the file was read in ("m", "cm", "mm" or "inch")
    path: Path | None = None

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass
class _Joint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list[str]


def _tokens(text: str):
    for number, line in enumerate(text.splitlines(), start=1):
        for token in line.replace("{", " { ").replace("}", " } ").split():
            yield number, token


def parse_bvh(text: str, path: str | os.PathLike | None = None) -> tuple[list[_Joint], np.ndarray, float]:
    """(joints in file order, (T, channels) motion values, frame time) of a BVH document."""
    stream = _tokens(text)
    joints: list[_Joint] = []
    stack: list[int] = []
    line = 0

    def take(expected: str | None = None) -> str:
        nonlocal line
        try:
            line, token = next(stream)
        except StopIteration:
            raise BVHError(f"the file ends early (expected {expected or 'more'})", path, line) from None
        if expected is not None and token.upper() != expected.upper():
            raise BVHError(f"expected {expected!r}, found {token!r}", path, line)
        return token

    def number() -> float:
        token = take()
        try:
            value = float(token)
        except ValueError:
            raise BVHError(f"expected a number, found {token!r}", path, line) from None
        if not np.isfinite(value):
            raise BVHError(f"a value is not finite ({token!r})", path, line)
        return value

    take("HIERARCHY")
    token = take()
    while True:
        keyword = token.upper()
        if keyword in ("ROOT", "JOINT"):
            if (keyword == "ROOT") != (not stack):
                raise BVHError(f"{token} where {'JOINT' if stack else 'ROOT'} was expected", path, line)
            name = take()
            take("{")
            take("OFFSET")
            offset = np.array([number(), number(), number()])
            take("CHANNELS")
            count_token = take()
            if not count_token.isdigit():
                raise BVHError(f"expected a channel count, found {count_token!r}", path, line)
            channels = [take() for _ in range(int(count_token))]
            for channel in channels:
                if channel.lower() not in {f"{a}{k}" for a in "xyz" for k in ("position", "rotation")}:
                    raise BVHError(f"unknown channel {channel!r} on joint {name!r}", path, line)
            joints.append(_Joint(name, stack[-1] if stack else -1, offset, [c.lower() for c in channels]))
            stack.append(len(joints) - 1)
        elif keyword == "END":
            take("Site")
            take("{")
            take("OFFSET")
            number(), number(), number()
            take("}")
        elif keyword == "}":
            if not stack:
                raise BVHError("a '}' closes nothing", path, line)
            stack.pop()
            if not stack:
                break
        else:
            raise BVHError(f"unexpected {token!r} in the hierarchy", path, line)
        token = take()
    take("MOTION")
    take("Frames:")
    frames_token = take()
    if not frames_token.isdigit() or int(frames_token) == 0:
        raise BVHError(f"expected a positive frame count, found {frames_token!r}", path, line)
    frames = int(frames_token)
    take("Frame")
    take("Time:")
    frame_time = number()
    if frame_time <= 0:
        raise BVHError(f"frame time must be positive, found {frame_time}", path, line)
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise BVHError(f"joint name {duplicate!r} is used twice", path)
    width = sum(len(j.channels) for j in joints)
    body = text.split("Frame Time:", 1)[1].split(None, 1)
    values_text = body[1] if len(body) > 1 else ""
    try:
        values = np.array(values_text.split(), dtype=np.float64)
    except ValueError:
        raise BVHError("the motion section holds something that is not a number", path) from None
    if values.size < frames * width:
        raise BVHError(
            f"the motion section has {values.size} values, fewer than {frames} frames x {width} channels", path
        )
    values = values[: frames * width].reshape(frames, width)
    if not np.isfinite(values).all():
        raise BVHError("the motion section holds values that are not finite", path)
    return joints, values, frame_time


def _world_positions(joints: list[_Joint], values: np.ndarray) -> np.ndarray:
    frames = len(values)
    positions = np.zeros((frames, len(joints), 3))
    rotations: list[Rotation] = []
    column = 0
    for index, joint in enumerate(joints):
        translation = np.broadcast_to(joint.offset, (frames, 3)).copy()
        axes, angle_columns = "", []
        for channel in joint.channels:
            axis = channel[0]
            if channel.endswith("position"):
                translation[:, "xyz".index(axis)] = values[:, column]
            else:
                axes += axis.upper()
                angle_columns.append(column)
            column += 1
        if axes:
            local = Rotation.from_euler(axes, values[:, angle_columns], degrees=True)
        else:
            local = Rotation.identity(frames)
        if joint.parent < 0:
            positions[:, index] = translation
            rotations.append(local)
        else:
            parent_rotation = rotations[joint.parent]
            positions[:, index] = positions[:, joint.parent] + parent_rotation.apply(translation)
            rotations.append(parent_rotation * local)
    return positions


def _guess_unit(positions: np.ndarray, joint_map: JointMap | None, names: list[str]) -> str:
    """The unit whose reading of the leg (hip to ankle, first frame) is nearest an adult's."""
    if joint_map is not None:
        hip, knee, ankle = (joint_map.position(positions[:1], names, j)[0] for j in (1, 4, 7))
        leg = np.linalg.norm(knee - hip) + np.linalg.norm(ankle - knee)
    else:
        leg = (positions[0, :, 1].max() - positions[0, :, 1].min()) / 2  # about half the height
    if not leg > 0:
        raise BVHError("the skeleton has no extent; cannot tell its unit")
    return min(_UNITS, key=lambda unit: abs(np.log(leg * _UNITS[unit] / _TYPICAL_LEG_M)))


def read_bvh(path: str | os.PathLike, unit: str = "auto", up: str = "y") -> BVHClip:
    """Every joint's world position (metres, Y up) per frame of a BVH file.

    unit: "auto" (from the leg length), or one of m, cm, mm, inch. up: the file's up axis, "y"
    (most files) or "z" (turned to Y up, keeping the handedness).
    """
    path = Path(path)
    if unit != "auto" and unit not in _UNITS:
        raise ValueError(f"unit must be 'auto' or one of {', '.join(_UNITS)}, got {unit!r}")
    if up not in ("y", "z"):
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    try:
        size = path.stat().st_size
        if size > MAX_BVH_BYTES:
            raise BVHError(f"the file has {size} bytes, more than the {MAX_BVH_BYTES} a BVH may have here", path)
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise BVHError("no such file", path) from None
    except IsADirectoryError:
        raise BVHError("is a folder, not a BVH file", path) from None
    except OSError as error:
        raise BVHError(f"cannot be read ({error.strerror or error})", path) from None
    joints, values, frame_time = parse_bvh(text, path)
    positions = _world_positions(joints, values)
    if up == "z":
        positions = positions[..., [0, 2, 1]] * np.array([1.0, 1.0, -1.0])
    names = [j.name for j in joints]
    joint_map = find_joint_map(names)
    if unit == "auto":
        unit = _guess_unit(positions, joint_map, names)
    positions = positions * _UNITS[unit]
    return BVHClip(tuple(names), tuple(j.parent for j in joints), positions, 1.0 / frame_time, unit, path)


def smpl_joints(clip: BVHClip, joint_map: JointMap | None = None) -> np.ndarray:
    """(T, 22, 3) the clip's joints in HumanML3D's t2m (SMPL) order, by its joint map.

    joint_map: by default the known map whose joints the file has; a BVHError names the joints
    a file lacks when none fits.
    """
    joint_map = joint_map or find_joint_map(list(clip.names))
    if joint_map is None:
        from backend.motion.joint_maps import missing_report

        raise BVHError(f"matches no known skeleton: {missing_report(list(clip.names))}", clip.path)
    return np.stack([joint_map.position(clip.positions, list(clip.names), j) for j in range(22)], axis=1)


def resample(joints: np.ndarray, fps: float, target_fps: float) -> np.ndarray:
    """(T', J, 3) positions linearly interpolated at target_fps over the clip's duration.

    Linear interpolation of positions shortens a fast-turning bone slightly between samples;
    HumanML3D's processing refits every bone to the target skeleton, so it does not reach the features.
    """
    if fps <= 0 or target_fps <= 0:
        raise ValueError(f"frame rates must be positive, got {fps} and {target_fps}")
    frames = len(joints)
    if frames < 2 or abs(fps - target_fps) < 1e-9:
        return np.asarray(joints, dtype=np.float64).copy()
    duration = (frames - 1) / fps
    times = np.arange(int(np.floor(duration * target_fps + 1e-9)) + 1) / target_fps
    source = times * fps
    low = np.clip(np.floor(source).astype(int), 0, frames - 1)
    high = np.clip(low + 1, 0, frames - 1)
    weight = (source - low)[:, None, None]
    return joints[low] * (1.0 - weight) + joints[high] * weight


def piece_ranges(frames: int, max_frames: int) -> list[tuple[int, int]]:
    """[start, end) frame ranges cutting `frames` joint frames into equal pieces whose features
    (one frame fewer than their joints) number at most `max_frames`."""
    if frames < 1 or max_frames < 1:
        raise ValueError(f"frames and max_frames must be >= 1, got {frames} and {max_frames}")
    count = max(1, int(np.ceil((frames - 1) / max_frames)))
    edges = np.linspace(0, frames - 1, count + 1).round().astype(int)
    return [(int(a), int(b) + 1) for a, b in zip(edges[:-1], edges[1:])]


def read_bvh_joints(path: str | os.PathLike, fps: float = 20.0) -> np.ndarray:
    """(T, 22, 3) t2m-order joints of a BVH file at `fps` (metres, Y up); a BVHError names the
    file and, for a skeleton no map knows, the joints it lacks."""
    clip = read_bvh(path)
    return resample(smpl_joints(clip), clip.fps, fps)
