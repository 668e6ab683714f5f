"""Retimed copies of training clips for the text-to-motion stage (beyond the paper): a clip played
faster or slower (backend.motion.tempo), captioned as the clip.

Why: in the embedded corpus an action's duration follows its count (a clap every 0.42 s, a jump
every 0.75 s, the tempo varying by 6%), so a generator conditioned on the clip's length can count by
the length alone and ignore the caption's number. It then claps four times for "claps five times"
when it is given a short five-clap clip's length. Copies played at another speed keep their counts
and captions but not their durations, so the number has to come from the text.

A copy is only drawn for a clip whose captions say nothing a new tempo would falsify. With the
corpus's generator keys that excludes the gaits (walk, jog, run: their cadence is what "walks"
against "runs" and "slowly" describe); without keys (HumanML3D, KIT-ML) there is no way to tell, so
any clip may be drawn and captions such as "walks quickly" may then be wrong for a copy.

    draw_retimings(clips, count, seed, max_frames, max_change, families=None) -> list[Retiming]
    retimed_features(reader, retiming) -> (frames, D) raw features
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from backend.motion.tempo import retime_features, retimed_length
from training.data.datasets import UNIT_LENGTH
from training.data.humanml3d import Clip, HumanML3DReader

# Families whose captions describe their tempo: never retimed.
TEMPO_FAMILIES = ("walk", "jog", "run")


@dataclass(frozen=True)
class Retiming:
    """Clip `clip` played at `speed` (> 1 faster), its first `frames` frames (a multiple of 4)."""

    clip: Clip
    speed: float
    frames: int


def draw_retimings(
    clips: Sequence[Clip],
    count: int,
    seed: int,
    max_frames: int,
    max_change: float,
    families: dict[str, tuple[str, ...]] | None = None,
) -> list[Retiming]:
    """`count` copies of whole captioned clips (drawn with replacement), each at a speed drawn
    log-uniformly from [1 / (1 + max_change), 1 + max_change] and limited so that it fits
    `max_frames`; with `families` (source id -> its action families) clips with a gait are skipped.
    Deterministic for `seed`."""
    if count < 0:
        raise ValueError(f"retimed copies must be >= 0, got {count}")
    if not 0.0 < max_change <= 1.0 and count:
        raise ValueError(f"max_change must be in (0, 1], got {max_change}")
    usable = [
        clip
        for clip in clips
        if clip.captions
        and not clip.is_subclip
        and clip.length >= 2 * UNIT_LENGTH
        and (
            families is None or (clip.source_id in families and not set(families[clip.source_id]) & set(TEMPO_FAMILIES))
        )
    ]
    if count and not usable:
        raise ValueError("retimed copies need whole captioned clips without a gait")
    rng = np.random.default_rng([seed, 0x7E])
    bound = math.log1p(max_change) if count else 0.0
    out: list[Retiming] = []
    for _ in range(count):
        clip = usable[int(rng.integers(len(usable)))]
        speed = math.exp(rng.uniform(-bound, bound))
        speed = max(speed, clip.length / max_frames)  # a slowed copy must still fit
        frames = retimed_length(clip.length, speed)
        frames = min(frames - frames % UNIT_LENGTH, max_frames)
        out.append(Retiming(clip, float(speed), int(frames)))
    return out


def retimed_features(reader: HumanML3DReader, retiming: Retiming) -> np.ndarray:
    """The copy's raw (unnormalised) feature frames."""
    features = retime_features(reader.features(retiming.clip), retiming.speed, reader.skeleton)
    return features[: retiming.frames]
