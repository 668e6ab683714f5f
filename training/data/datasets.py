"""torch Datasets over HumanML3D-layout clips for the training and evaluation stages (no model code).

Every random choice of an item (window offset, caption, length) comes from a generator seeded with
(seed, epoch, index), so an item is the same whichever worker makes it and in whatever order; call
`set_epoch(e)` to draw new windows and captions each epoch (DataLoader workers see the change when
they are started for the epoch, i.e. with persistent_workers=False).

Items are dicts with fixed shapes, so batches also come out of torch's default collate; the collate
functions below trim the padding to the batch's longest item (a multiple of 4) and keep the ids.

    motion: FloatTensor (L, D), normalised, zero after `length`
    mask:   BoolTensor (L,), True on the first `length` frames
    length: int, a multiple of 4
    id, source_id: str (source_id is the feature file: sub-clips and whole clips of one file share it)
    text, tokens: str, list[str] ("word/POS") for the text-motion datasets
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from training.data.humanml3d import MOMASK_MAX_FRAMES, Clip, ClipSet, HumanML3DReader

UNIT_LENGTH = 4  # frames per VQ token (temporal downsampling x4)


def _check_multiple(name: str, value: int, unit: int = UNIT_LENGTH) -> None:
    if value <= 0 or value % unit:
        raise ValueError(f"{name} must be a positive multiple of {unit}, got {value}")


class _ClipDataset(Dataset):
    """Shared part: the clips of one split, the normaliser and the per-item random generator."""

    def __init__(self, reader: HumanML3DReader, clips: ClipSet, normalizer, seed: int, pad_to: int):
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.reader = reader
        self.clips = clips
        self.normalizer = normalizer if normalizer is not None else reader.normalizer()
        self.seed = seed
        self.epoch = 0
        self.pad_to = pad_to

    @property
    def skipped(self) -> dict[str, int]:
        return dict(self.clips.skipped)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.clips)

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, index])

    def _motion_item(self, clip: Clip, offset: int, length: int) -> dict:
        return self._padded_item(self.reader.features(clip)[offset : offset + length], clip.id, clip.source_id, offset)

    def _padded_item(self, features: np.ndarray, item_id: str, source_id: str, offset: int = 0) -> dict:
        """Raw feature frames (L, D) -> the item: normalised, padded to `pad_to`, with its mask; `offset`
        is the first frame of the features within the item's clip (so id, offset and length name a
        crop)."""
        length = features.shape[0]
        normalised = np.asarray(self.normalizer.normalize(features), dtype=np.float32)
        motion = torch.zeros(self.pad_to, normalised.shape[1], dtype=torch.float32)
        motion[:length] = torch.from_numpy(normalised)
        mask = torch.zeros(self.pad_to, dtype=torch.bool)
        mask[:length] = True
        return {
            "motion": motion,
            "mask": mask,
            "length": length,
            "id": item_id,
            "source_id": source_id,
            "offset": int(offset),
        }


class MotionWindowDataset(_ClipDataset):
    """Random windows of `window` frames for VQ-VAE training, one per clip per epoch.

    A clip of at least `window` frames gives a window at a random offset; a shorter one is used whole,
    cut to a multiple of 4 frames (random offset) and padded. Whole feature files are used (no caption
    crops, no texts needed), dropping those shorter than `min_frames` (None: the skeleton's).
    """

    def __init__(
        self,
        reader: HumanML3DReader,
        split: str = "train",
        *,
        window: int = 64,
        seed: int = 0,
        normalizer=None,
        min_frames: int | None = None,
        max_frames: int | None = None,
    ):
        _check_multiple("window", window)
        clips = reader.clips(split, captions=False, min_frames=min_frames, max_frames=max_frames)
        short = [clip.id for clip in clips if clip.length < UNIT_LENGTH]
        if short:
            raise ValueError(
                f"clips shorter than {UNIT_LENGTH} frames cannot be used (e.g. {short[0]!r}); raise min_frames"
            )
        super().__init__(reader, clips, normalizer, seed, pad_to=window)
        self.window = window

    def __getitem__(self, index: int) -> dict:
        clip = self.clips[index]
        rng = self._rng(index)
        length = min(self.window, clip.length - clip.length % UNIT_LENGTH)
        offset = int(rng.integers(0, clip.length - length + 1))
        return self._motion_item(clip, offset, length)


def choose_length(
    frames: int, rng: np.random.Generator, *, max_length: int, min_length: int, shorten_probability: float
) -> int:
    """MoMask's crop length: `frames` rounded down to a multiple of 4, one unit shorter with
    probability `shorten_probability` (MoMask: 1/3) as long as that keeps it >= `min_length`,
    and at most `max_length`."""
    length = min(frames - frames % UNIT_LENGTH, max_length)
    # The draw happens whatever the outcome, so later draws do not depend on the clip's length.
    if rng.random() < shorten_probability and length - UNIT_LENGTH >= min_length:
        length -= UNIT_LENGTH
    return length


class TextMotionDataset(_ClipDataset):
    """(caption, motion) pairs for the text-motion stages, following MoMask's training loader.

    A random caption of the clip per item and epoch; the motion is cut to a multiple of 4 frames (one
    unit shorter a third of the time, as MoMask) at most `max_length`, at a random offset, normalised,
    and padded to `max_length`. Clips as HumanML3DReader.clips(split) gives them (sub-clips included).
    """

    def __init__(
        self,
        reader: HumanML3DReader,
        split: str = "train",
        *,
        seed: int = 0,
        normalizer=None,
        max_length: int = 196,
        shorten_probability: float = 1 / 3,
        min_frames: int | None = None,
        max_frames: int | None = MOMASK_MAX_FRAMES,
        clips: ClipSet | None = None,
    ):
        _check_multiple("max_length", max_length)
        if not 0.0 <= shorten_probability <= 1.0:
            raise ValueError(f"shorten_probability must be in [0, 1], got {shorten_probability}")
        if clips is None:
            clips = reader.clips(split, captions=True, min_frames=min_frames, max_frames=max_frames)
        short = [clip.id for clip in clips if clip.length < UNIT_LENGTH]
        if short:
            raise ValueError(
                f"clips shorter than {UNIT_LENGTH} frames cannot be used (e.g. {short[0]!r}); raise min_frames"
            )
        super().__init__(reader, clips, normalizer, seed, pad_to=max_length)
        self.max_length = max_length
        self.shorten_probability = shorten_probability
        self.min_length = UNIT_LENGTH

    def __getitem__(self, index: int) -> dict:
        clip = self.clips[index]
        rng = self._rng(index)
        caption = clip.captions[int(rng.integers(len(clip.captions)))]
        length = choose_length(
            clip.length,
            rng,
            max_length=self.max_length,
            min_length=self.min_length,
            shorten_probability=self.shorten_probability,
        )
        offset = int(rng.integers(0, clip.length - length + 1))
        item = self._motion_item(clip, offset, length)
        item["text"] = caption.text
        item["tokens"] = list(caption.tokens)
        return item


class EvalTextMotionDataset(TextMotionDataset):
    """MoMask's evaluation protocol over a split (default test): a random caption per item, lengths
    from min_frames (t2m 40, kit 24) to 196 in multiples of 4, random offsets; every draw fixed by
    `seed` (one seed per evaluation repeat), so repeats differ and reruns agree.

    Unlike MoMask, the one-unit shortening never takes a clip below min_frames (MoMask lets a 40-frame
    clip become 36), so every length lies in [min_frames, 196].
    """

    def __init__(
        self,
        reader: HumanML3DReader,
        split: str = "test",
        *,
        seed: int = 0,
        normalizer=None,
        max_length: int = 196,
        shorten_probability: float = 1 / 3,
        min_frames: int | None = None,
        max_frames: int | None = MOMASK_MAX_FRAMES,
        clips: ClipSet | None = None,
    ):
        super().__init__(
            reader,
            split,
            seed=seed,
            normalizer=normalizer,
            max_length=max_length,
            shorten_probability=shorten_probability,
            min_frames=min_frames,
            max_frames=max_frames,
            clips=clips,
        )
        self.min_length = reader.skeleton.min_frames if min_frames is None else max(min_frames, UNIT_LENGTH)

    def with_seed(self, seed: int) -> "EvalTextMotionDataset":
        """The same clips (nothing re-read) with another seed: one per evaluation repeat."""
        return EvalTextMotionDataset(
            self.reader,
            self.clips.split,
            seed=seed,
            normalizer=self.normalizer,
            max_length=self.max_length,
            shorten_probability=self.shorten_probability,
            min_frames=self.min_length,
            clips=self.clips,
        )


def _round_up(value: int, unit: int) -> int:
    return -(-value // unit) * unit


def collate_motion(items: Sequence[dict], pad_to: int | None = None) -> dict:
    """Stack items, trimming padding to the longest item (rounded up to 4) or padding to `pad_to`.

    Returns motion (B, L, D) float, mask (B, L) bool, lengths (B,) long, ids / source_ids: list[str],
    and offsets: list[int] (each item's first frame within its clip) when every item has one.
    """
    if not items:
        raise ValueError("cannot collate an empty batch")
    lengths = [int(item["length"]) for item in items]
    longest = _round_up(max(lengths), UNIT_LENGTH)
    if pad_to is not None:
        if pad_to < longest:
            raise ValueError(f"pad_to={pad_to} is shorter than the longest item ({longest} frames)")
        longest = pad_to
    dim = items[0]["motion"].shape[-1]
    motion = torch.zeros(len(items), longest, dim, dtype=torch.float32)
    mask = torch.zeros(len(items), longest, dtype=torch.bool)
    for row, (item, length) in enumerate(zip(items, lengths)):
        motion[row, :length] = item["motion"][:length]
        mask[row, :length] = True
    batch = {
        "motion": motion,
        "mask": mask,
        "lengths": torch.tensor(lengths, dtype=torch.long),
        "ids": [item["id"] for item in items],
    }
    if all("source_id" in item for item in items):
        batch["source_ids"] = [item["source_id"] for item in items]
    if all("offset" in item for item in items):
        batch["offsets"] = [int(item["offset"]) for item in items]
    return batch


def collate_text_motion(items: Sequence[dict], pad_to: int | None = None) -> dict:
    """collate_motion plus texts: list[str] and tokens: list[list[str]]."""
    batch = collate_motion(items, pad_to)
    batch["texts"] = [item["text"] for item in items]
    batch["tokens"] = [item["tokens"] for item in items]
    return batch
