"""Locomotion generated along a path: as long as the path needs, then warped onto it.

    result = generate_path_follow(engine, "a person walks", path, seed=0)   # path: (N, 2) ground (x, z)
    result.joints        # (F, 22, 3) float32 on the path, fitted and foot-locked once after the warp
    seconds, speed = locomotion_seconds(engine, "a person walks", length_m)
    points = read_path_file(open("path.txt").read())   # `x z` or `x y z` a line (the CLI's --path FILE)

How much locomotion a path needs depends on the prompt ("an old man walks slowly" covers a metre in
the time "someone jogs" covers three): a probe clip of the prompt (`PROBE_SECONDS`, the request's
seed) is generated and its steady speed measured (`backend.motion.path_follow.locomotion_speed`),
and the path's length at that speed (plus a second to get going, times a 15% margin) is what is
generated: through `backend.sequence` (clips of at most one model length, each in-painted after the
last, so past 9.8 s too), without the foot lock (it belongs after the warp). Should the generated
motion still fall short of the path (a slower stretch), it is generated once more for the length its
measured speed needs; a motion that still falls short ends before the path does (`reached_end`).
Then `backend.motion.path_follow.follow_path`: the warp, and the fit and the foot lock once, on the
planted frames the unwarped motion had.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from backend.motion.path_follow import (
    DEFAULT_WARP,
    PathWarp,
    WarpConfig,
    follow_path,
    ground_path,
    locomotion_speed,
    path_length,
    seconds_for_path,
    travelled_distance,
)
from backend.sequence import MAX_TOTAL_SECONDS, Segment, SequenceCancelled, generate_sequence
from backend.text_checks import check_text

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from backend.service.engine import Engine

PROBE_SECONDS = 6.0  # long enough for three strides past the start-up second
PIECE_SECONDS = 9.0  # the motion is asked for in segments of at most this (progress per segment)
MIN_SPEED = 0.2  # m/s: slower, the prompt is not locomotion (it would need minutes per metre)


@dataclass(frozen=True)
class PathResult:
    joints: np.ndarray  # (F, 22, 3) float32 on the path: warped, fitted and (with foot_lock) locked
    fps: float
    path_length: float  # metres
    speed: float  # m/s, the probe's steady speed
    seconds: float  # seconds of locomotion generated (F / fps of them are used)
    reached_end: bool  # whether the motion covered the whole path
    source: np.ndarray  # (T, 22, 3) the generated locomotion before the warp (fitted, not locked)
    planted: np.ndarray  # (F, 4) the planted contacts the lock used (from the unwarped motion)
    warp: PathWarp
    fit: dict
    lock: dict | None


def probe_speed(
    engine: Engine,
    prompt: str,
    *,
    seed: int = 0,
    seconds: float = PROBE_SECONDS,
    guidance: float | None = None,
    iterations: int | None = None,
) -> float:
    """The prompt's steady walking speed (m/s), measured on one generated clip of `seconds`."""
    check_text(prompt, "prompt")
    clip = (
        engine.generate(
            [prompt], seconds=seconds, seed=seed, guidance=guidance, iterations=iterations, foot_lock=False
        )[0]
        .samples[0]
        .joints
    )
    try:
        return locomotion_speed(clip, engine.bundle.fps)
    except ValueError as error:
        if "does not travel" in str(error):
            return 0.0
        raise


def locomotion_seconds(
    engine: Engine,
    prompt: str,
    length: float,
    *,
    seed: int = 0,
    guidance: float | None = None,
    iterations: int | None = None,
) -> tuple[float, float]:
    """(seconds of locomotion for `length` metres, the probe's speed in m/s) for the prompt.
    ValueError when the prompt does not travel (slower than MIN_SPEED) or the path would need more
    than backend.sequence's MAX_TOTAL_SECONDS."""
    speed = probe_speed(engine, prompt, seed=seed, guidance=guidance, iterations=iterations)
    if speed < MIN_SPEED:
        raise ValueError(
            f"prompt: {prompt!r} travels at {speed:.2f} m/s, slower than the {MIN_SPEED} m/s a path "
            f"needs; ask for locomotion (walks, jogs, runs)"
        )
    seconds = seconds_for_path(length, speed)
    if seconds > MAX_TOTAL_SECONDS:
        raise ValueError(
            f"path: {length:.1f} m at {speed:.2f} m/s needs {seconds:.0f} s of motion, more than the "
            f"{MAX_TOTAL_SECONDS:g} s a motion may last"
        )
    return seconds, speed


MAX_PATH_FILE_POINTS = 100_000  # a path file's lines at most (the service takes 4,096 points)


def read_path_file(text: str) -> np.ndarray:
    """A path file's points: one `x z` or `x y z` a line (metres, the joints' frame: Y up; numbers
    separated by spaces, tabs or commas), blank lines and lines starting with # skipped; every line
    as wide as the first. (N, 2) or (N, 3) float64; ValueError naming the line at fault."""
    rows, width, first = [], None, None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.replace(",", " ").split()
        if len(fields) not in (2, 3):
            raise ValueError(f"line {number}: expected `x z` or `x y z` (metres, Y up); got {line.strip()!r}")
        if width is None:
            width, first = len(fields), number
        elif len(fields) != width:
            raise ValueError(
                f"line {number}: {len(fields)} numbers, but line {first} has {width}: every point is written alike"
            )
        try:
            values = [float(field) for field in fields]
        except ValueError:
            raise ValueError(f"line {number}: {line.strip()!r} holds something that is not a number") from None
        if not all(math.isfinite(value) for value in values):
            raise ValueError(f"line {number}: {line.strip()!r} holds NaN or inf")
        rows.append(values)
        if len(rows) > MAX_PATH_FILE_POINTS:
            raise ValueError(f"more than {MAX_PATH_FILE_POINTS:,} points")
    if len(rows) < 2:
        raise ValueError(f"{len(rows)} point(s); a path needs at least 2 (one `x z` or `x y z` a line)")
    points = np.asarray(rows, dtype=np.float64)
    ground_path(points)  # at least 2 distinct points
    return points


def _segments(prompt: str, seconds: float) -> list[Segment]:
    count = max(1, math.ceil(seconds / PIECE_SECONDS))
    return [Segment(prompt, seconds / count)] * count


def generate_path_follow(
    engine: Engine,
    prompt: str,
    path: ArrayLike,
    *,
    seed: int = 0,
    guidance: float | None = None,
    iterations: int | None = None,
    foot_lock: bool = True,
    config: WarpConfig = DEFAULT_WARP,
    progress: Callable[[int, int], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> PathResult:
    """Locomotion for `prompt` along `path` ((N, 2) ground (x, z) or (N, 3) Y-up points, metres; see
    backend.motion.path_follow), starting at the path's first point facing along it.
    `progress(done, total)` after the probe and after each generated segment; `cancelled()` is asked
    before each (SequenceCancelled)."""
    check_text(prompt, "prompt")
    length = path_length(path)
    fps = float(engine.bundle.fps)
    if cancelled is not None and cancelled():
        raise SequenceCancelled("stopped before the speed probe")
    seconds, speed = locomotion_seconds(engine, prompt, length, seed=seed, guidance=guidance, iterations=iterations)
    segments = _segments(prompt, seconds)
    total = 1 + len(segments)
    if progress is not None:
        progress(1, total)

    def generate(parts: list[Segment], offset: int) -> np.ndarray:
        report = None if progress is None else (lambda done, _: progress(offset + done, total))
        return generate_sequence(
            engine,
            parts,
            seed=seed,
            guidance=guidance,
            iterations=iterations,
            foot_lock=False,
            progress=report,
            cancelled=cancelled,
        ).joints

    source = generate(segments, 1)
    covered = travelled_distance(source, fps, config)
    if covered < length:
        # once more, for the length this motion's own speed needs
        needed = min(MAX_TOTAL_SECONDS, seconds * length / max(covered, 1e-6) * 1.1)
        segments = _segments(prompt, needed)
        total += len(segments)
        source = generate(segments, total - len(segments))
        seconds = needed
    from backend.motion.features import features_from_joints

    contacts = features_from_joints(source, engine.bundle.skeleton)[:, -4:]  # as backend.sequence takes them
    followed = follow_path(source, contacts, path, fps, foot_lock=foot_lock, config=config)
    return PathResult(
        joints=followed.joints,
        fps=fps,
        path_length=length,
        speed=speed,
        seconds=seconds,
        reached_end=followed.warp.reached_end,
        source=source,
        planted=followed.planted,
        warp=followed.warp,
        fit=followed.fit,
        lock=followed.lock,
    )
