"""Sequences: a list of (prompt, seconds) made into one continuous motion of any length.

    result = generate_sequence(engine, [Segment("a person walks forward", 4), Segment("waves", 3)])

The first segment is generated from its text; each later one is in-painted after the motion so far:
the last PREFIX_FRAMES frames are kept as a prefix (the model sees where the body is and how it
moves) and the new text fills the rest, placed where the prefix stands (root and facing carried on
by the in-painting's alignment). A segment longer than one clip allows is made of several clips of
the same text. At each seam the new frames are corrected toward the motion's constant-velocity
continuation, the correction fading over BLEND_FRAMES, so position and velocity are continuous.
The skeleton fit and the foot lock run once over the whole sequence, so a planted foot can span a
seam.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

MAX_SEGMENTS = 64
MAX_TOTAL_SECONDS = 300.0
PREFIX_FRAMES = 8  # 0.4 s at 20 fps: two tokens of context
BLEND_FRAMES = 6


class SequenceError(ValueError):
    """A sequence request that cannot be made, naming the segment at fault."""


class SequenceCancelled(Exception):
    """The caller asked to stop between segments."""


@dataclass(frozen=True)
class Segment:
    text: str
    seconds: float


@dataclass(frozen=True)
class SequenceResult:
    joints: np.ndarray  # (T, J, 3) float32, fitted and (with foot_lock) locked
    fps: float
    segments: list[dict]  # per segment: text, start and end frame of its part of `joints`
    fit: dict | None
    lock: dict | None


def validate_segments(segments: Sequence, fps: float = 20.0) -> list[Segment]:
    """Segments as Segment, checked: 1 to MAX_SEGMENTS, each a non-empty text and at least 0.4 s,
    MAX_TOTAL_SECONDS in all."""
    items = list(segments)
    if not items:
        raise SequenceError("segments: a sequence needs at least one segment")
    if len(items) > MAX_SEGMENTS:
        raise SequenceError(f"segments: {len(items)} segments, more than the {MAX_SEGMENTS} a sequence may have")
    checked = []
    for index, item in enumerate(items):
        text, seconds = (item.text, item.seconds) if isinstance(item, Segment) else item
        if not isinstance(text, str) or not text.strip():
            raise SequenceError(f"segment {index}: the text is empty")
        if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
            raise SequenceError(f"segment {index}: seconds must be a number, got {seconds!r}")
        if seconds < 4 * 2 / fps:
            raise SequenceError(f"segment {index}: {seconds:g} s is shorter than the {8 / fps:g} s a segment needs")
        checked.append(Segment(text.strip(), float(seconds)))
    total = sum(s.seconds for s in checked)
    if total > MAX_TOTAL_SECONDS:
        raise SequenceError(f"segments: {total:g} s in all, more than the {MAX_TOTAL_SECONDS:g} s a sequence may last")
    return checked


def blend_seam(previous: np.ndarray, new: np.ndarray, blend: int = BLEND_FRAMES) -> np.ndarray:
    """The new frames (N, J, 3) corrected so that they continue `previous` (>= 2 frames) at constant
    velocity at the seam; the correction fades out linearly over `blend` frames."""
    expected = 2 * previous[-1] - previous[-2]
    offset = expected - new[0]
    weights = np.clip(1.0 - np.arange(len(new)) / max(blend, 1), 0.0, 1.0)[:, None, None]
    return new + weights * offset


def _pieces(frames: int, longest: int, unit: int) -> list[int]:
    """Split `frames` into pieces of at most `longest` frames, each a multiple of `unit`."""
    count = max(1, math.ceil(frames / longest))
    base = frames / count
    sizes = [max(unit * 2, int(round(base / unit)) * unit) for _ in range(count)]
    return [min(size, longest) for size in sizes]


def generate_sequence(engine, segments: Sequence, *, seed: int = 0, guidance: float | None = None,
                      iterations: int | None = None, foot_lock: bool = True,
                      progress: Callable[[int, int], None] | None = None,
                      cancelled: Callable[[], bool] | None = None) -> SequenceResult:
    """One motion for all segments (see the module docstring). `progress(done, total)` after each
    segment; `cancelled()` is asked before each and stops with SequenceCancelled."""
    from backend.generation import finish_motion
    from backend.motion.features import features_from_joints

    fps = engine.bundle.fps
    checked = validate_segments(segments, fps)
    models_max = engine.max_frames
    unit = 4
    longest_first = models_max // unit * unit
    longest_next = (models_max - PREFIX_FRAMES) // unit * unit
    motion: np.ndarray | None = None
    spans: list[dict] = []
    for index, segment in enumerate(checked):
        if cancelled is not None and cancelled():
            raise SequenceCancelled(f"stopped before segment {index}")
        wanted = max(unit * 2, int(round(segment.seconds * fps / unit)) * unit)
        start = 0 if motion is None else len(motion)
        for part, frames in enumerate(_pieces(wanted, longest_first if motion is None else longest_next, unit)):
            part_seed = seed + 1000 * index + part
            if motion is None:
                generated = engine.generate([segment.text], frames=frames, seed=part_seed, guidance=guidance,
                                            iterations=iterations, foot_lock=False)[0]
                motion = np.asarray(generated.samples[0].joints, dtype=np.float64)
                continue
            prefix = motion[-(PREFIX_FRAMES + 1):]  # one frame more: a kept range lies within T - 1 frames
            result = engine.inpaint(segment.text, prefix, keep=[(0, PREFIX_FRAMES)], frames=PREFIX_FRAMES + frames,
                                    seed=part_seed, guidance=guidance, iterations=iterations, align=True,
                                    foot_lock=False)
            new = np.asarray(result.samples[0].joints, dtype=np.float64)[PREFIX_FRAMES:]
            motion = np.concatenate([motion, blend_seam(motion, new)])
        spans.append({"text": segment.text, "start": start, "end": len(motion), "seconds": segment.seconds})
        if progress is not None:
            progress(index + 1, len(checked))
    contacts = features_from_joints(motion, engine.bundle.skeleton)[:, -4:]
    finished = finish_motion(motion, contacts, foot_lock=foot_lock, skeleton=engine.bundle.skeleton, fps=fps)
    return SequenceResult(joints=finished.joints, fps=fps, segments=spans, fit=finished.fit, lock=finished.lock)


def read_sequence_file(text: str) -> list[Segment]:
    """Segments from a sequence file: one `seconds<TAB>prompt` a line; blank lines and lines
    starting with # are skipped. A SequenceError names the line at fault."""
    segments = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        seconds, tab, prompt = line.partition("\t")
        if not tab:
            raise SequenceError(f"line {number}: expected seconds, a tab and the prompt; got {line!r}")
        try:
            value = float(seconds)
        except ValueError:
            raise SequenceError(f"line {number}: {seconds!r} is not a number of seconds") from None
        segments.append(Segment(prompt, value))
    return segments
