"""Sequences: a list of (prompt, seconds) made into one continuous motion of any length.

    result = generate_sequence(engine, [Segment("a person walks forward", 4), Segment("waves", 3)])

The first segment is generated from its text; each later one is in-painted after the motion so far:
the last PREFIX_FRAMES frames are kept as a prefix (the model sees where the body is and how it
moves) and the new text fills the rest. The in-painted clip is placed where the prefix stands (the
rotation about +Y and the translation that fit its kept frames onto the prefix: root and facing
carried on), but its frames continue the model's reconstruction of the prefix, which misses the
prefix by a few centimetres on average and by tens of centimetres at a knee or a wrist (the default
bundle: 2-6 cm, up to 47 cm): pasting the prefix in would leave that gap at the seam. So the seam
is made on the model's own frames: the clip's frames from the prefix's last one on, corrected by
what the reconstruction misses there (the root's position and the bones' directions, and their
velocities), the correction fading out smoothly over BLEND_FRAMES (`blend_seam`, an
inertialization that keeps every bone's length). A segment longer than one clip allows is made of
several clips of the same text, joined alike. Segment boundaries sit on the frames nearest to the
summed seconds (generated in whole 4-frame tokens, then cut), so they do not drift over many
segments. The skeleton fit and the foot lock run once over the whole sequence, so a planted foot
can span a seam.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from backend.service.engine import Engine

MAX_SEGMENTS = 64
MAX_TOTAL_SECONDS = 300.0
PREFIX_FRAMES = 8  # 0.4 s at 20 fps: two tokens of context (16 or 24 did not make seams smaller)
# 1 s: the reconstruction's miss, up to tens of centimetres at a limb, spread so that the correction adds
# a fraction of the segments' median acceleration (on 21 seams of the default bundle, at most 4x with 6
# frames, 2.9x with 10, 0.8x with 20 blending positions, 1.7x with 20 turning bones; benchmarks/sequence_eval.py)
BLEND_FRAMES = 20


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


def _quintic(start: np.ndarray, velocity: np.ndarray, k: np.ndarray, span: float) -> np.ndarray:
    """The inertialization curve at frames k (0 .. span): `start` with slope `velocity` and no
    curvature at k = 0, zero with zero slope and curvature from k = span on."""
    t = k / span
    return (
        start
        + velocity * k
        - (10 * start + 6 * velocity * span) * t**3
        + (15 * start + 8 * velocity * span) * t**4
        - (6 * start + 3 * velocity * span) * t**5
    )


def blend_seam(
    previous: np.ndarray, overlapping: np.ndarray, parents: Sequence[int], blend: int = BLEND_FRAMES
) -> np.ndarray:
    """The frames that follow `previous` (>= 2 frames, (T, J, 3)), made from `overlapping` (N + 2, J, 3):
    a motion whose first two frames are another version of the last two of `previous` (the
    model's reconstruction of them) and whose N frames after those go on from there.

    Those N frames come back corrected by what `overlapping` misses at `previous`' last frame, as
    inertialization does: the root's position and every bone's direction (the unit vector from its
    parent, `parents[j]`, -1 for a root; parents before children) get the quintic correction that
    starts at the miss with the velocity miss and no acceleration and reaches zero, with zero
    velocity and acceleration, `blend` frames later. Each bone keeps its length in `overlapping`,
    so no limb stretches during the blend: blending positions did (up to 0.57 m at a forearm on the
    default bundle's seams), and the skeleton fit then flipped elbows there. Position and velocity
    are continuous at the seam, and the correction adds no jump where it ends."""
    parents = np.asarray(parents)
    if np.any(parents >= np.arange(len(parents))):
        raise ValueError("parents must come before their children")
    bones = parents >= 0
    span = float(max(blend, 1))
    k = np.minimum(np.arange(len(overlapping) - 1, dtype=np.float64), span)[:, None, None]  # 0: the shared frame

    def directions(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vectors = joints[:, bones] - joints[:, parents[bones]]
        lengths = np.linalg.norm(vectors, axis=-1, keepdims=True)
        return vectors / np.maximum(lengths, 1e-12), lengths

    def corrected(ours: np.ndarray, theirs: np.ndarray) -> np.ndarray:  # ours: the last two frames of previous
        return theirs[1:] + _quintic(ours[-1] - theirs[1], (ours[-1] - ours[-2]) - (theirs[1] - theirs[0]), k, span)

    before, _ = directions(previous[-2:])
    model, lengths = directions(overlapping)
    bent = corrected(before, model)
    bent /= np.maximum(np.linalg.norm(bent, axis=-1, keepdims=True), 1e-12)
    out = np.empty((len(overlapping) - 1, *overlapping.shape[1:]))
    out[:, ~bones] = corrected(previous[-2:, ~bones], overlapping[:, ~bones])
    column = np.cumsum(bones) - 1  # joint j's bone among the bones
    for j in np.flatnonzero(bones):
        out[:, j] = out[:, parents[j]] + lengths[1:, column[j]] * bent[:, column[j]]
    return out[1:]


def _pieces(frames: int, longest: int, unit: int, overlap: int = 0) -> list[int]:
    """Clip lengths (multiples of `unit`, at least 2 units, at most `longest`) of the fewest clips
    that together give at least `frames` new frames when each gives its length less `overlap`."""
    count = max(1, math.ceil(frames / (longest - overlap)))
    units = max(2 * count, math.ceil((frames + count * overlap) / unit))
    base, extra = divmod(units, count)
    return [(base + (i < extra)) * unit for i in range(count)]


def segment_frames(segments: Sequence[Segment], fps: float) -> list[tuple[int, int]]:
    """[start, end) frames of each segment: its boundaries on the frames nearest the summed seconds
    (rounding each length alone would let them drift a frame or two per segment)."""
    bounds = [0] + [int(round(total * fps)) for total in np.cumsum([s.seconds for s in segments])]
    return list(zip(bounds[:-1], bounds[1:]))


def generate_sequence(
    engine: Engine,
    segments: Sequence,
    *,
    seed: int = 0,
    guidance: float | None = None,
    iterations: int | None = None,
    foot_lock: bool = True,
    progress: Callable[[int, int], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> SequenceResult:
    """One motion for all segments (see the module docstring). `progress(done, total)` after each
    segment; `cancelled()` is asked before each and stops with SequenceCancelled."""
    from backend.generation import finish_motion
    from backend.motion.features import features_from_joints

    fps = engine.bundle.fps
    checked = validate_segments(segments, fps)
    unit = 4
    longest = (engine.max_frames - PREFIX_FRAMES) // unit * unit  # an in-painted clip holds the prefix too
    motion: np.ndarray | None = None
    spans: list[dict] = []
    for index, (segment, (start, end)) in enumerate(zip(checked, segment_frames(checked, fps))):
        if cancelled is not None and cancelled():
            raise SequenceCancelled(f"stopped before segment {index}")
        # each in-painted clip gives its length less the frame it shares with the motion; whole tokens, cut below
        for part, frames in enumerate(_pieces(end - start, longest, unit, overlap=1)):
            part_seed = seed + 1000 * index + part
            if motion is None:
                generated = engine.generate(
                    [segment.text],
                    frames=frames,
                    seed=part_seed,
                    guidance=guidance,
                    iterations=iterations,
                    foot_lock=False,
                )[0]
                motion = np.asarray(generated.samples[0].joints, dtype=np.float64)
                continue
            motion = np.concatenate(
                [motion, _continued(engine, motion, segment.text, frames, part_seed, guidance, iterations)]
            )
        motion = motion[:end]
        spans.append({"text": segment.text, "start": start, "end": end, "seconds": segment.seconds})
        if progress is not None:
            progress(index + 1, len(checked))
    contacts = features_from_joints(motion, engine.bundle.skeleton)[:, -4:]
    finished = finish_motion(motion, contacts, foot_lock=foot_lock, skeleton=engine.bundle.skeleton, fps=fps)
    return SequenceResult(joints=finished.joints, fps=fps, segments=spans, fit=finished.fit, lock=finished.lock)


def _continued(
    engine: Engine,
    motion: np.ndarray,
    text: str,
    frames: int,
    seed: int,
    guidance: float | None,
    iterations: int | None,
) -> np.ndarray:
    """`frames` - 1 new frames for `text` after `motion`: in-painted with its last PREFIX_FRAMES
    kept, placed on them, joined by `blend_seam` on the model's own frames (its reconstruction of
    the prefix, not the prefix pasted in: that would leave the gap the reconstruction misses by)."""
    from backend.generation import align_to_reference

    prefix = motion[-(PREFIX_FRAMES + 1) :]  # one frame more: a kept range lies within T - 1 frames
    keep = [(0, PREFIX_FRAMES)]
    result = engine.inpaint(
        text,
        prefix,
        keep=keep,
        frames=PREFIX_FRAMES + frames,
        seed=seed,
        guidance=guidance,
        iterations=iterations,
        align=False,
        foot_lock=False,
    )
    from backend.motion.skeleton import get_skeleton

    placed = align_to_reference(np.asarray(result.samples[0].joints, dtype=np.float64), prefix, keep)
    # placed[PREFIX_FRAMES - 1] and placed[PREFIX_FRAMES] are the model's versions of motion[-2] and motion[-1]
    return blend_seam(motion, placed[PREFIX_FRAMES - 1 :], get_skeleton(engine.bundle.skeleton).parents)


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
        try:  # each line's own faults named by its line (the counts and the total are checked on all)
            segments += validate_segments([Segment(prompt, value)])
        except SequenceError as error:
            raise SequenceError(f"line {number}: {str(error).removeprefix('segment 0: ')}") from None
    return segments
