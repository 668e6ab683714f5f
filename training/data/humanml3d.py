"""Reader for data sets in the HumanML3D on-disk layout (HumanML3D itself, KIT-ML, the embedded corpus).

    root/new_joint_vecs/<id>.npy   (T, D) features, D = 263 (t2m) or 251 (kit)
    root/new_joints/<id>.npy       (T, J, 3) joints recovered from the features (same T)
    root/texts/<id>.txt            caption lines, see training.data.texts
    root/Mean.npy, root/Std.npy    (D,) normalisation statistics (optional; other paths may be given)
    root/<split>.txt               one id per line: train, val, test, train_val, all, ...

Clips follow MoMask's text-motion loaders: a file shorter than the skeleton's `min_frames` or longer
than `max_frames` (MoMask keeps < 200 frames) is skipped whole; every timed caption becomes a sub-clip
of its own, cropped to [start * fps, end * fps) and skipped when too short or too long; the untimed
(`0.0#0.0`) captions stay with the whole clip, which exists only if it has at least one. Every skip is
counted, and each `clips()` call logs one summary warning. Features are read lazily, one file at a time,
and kept in memory only when `cache=True`.

A merged folder (training.data.mix) may list how often each train clip is taken (weights.json);
`clips()` repeats those clips that many times.

Crops use the skeleton's frame rate (KIT 12.5 fps); MoMask multiplies by 20 for KIT too, which only
matters for timed KIT captions.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.motion.skeleton import SKELETONS, Skeleton, get_skeleton
from training.data.errors import DataError
from training.data.mix import read_weights
from training.data.texts import Caption, read_captions

logger = logging.getLogger(__name__)

# MoMask drops every clip (and sub-clip) of 200 frames or more from its text-motion data sets.
MOMASK_MAX_FRAMES = 199

SKIP_REASONS = {
    "clip_too_short": "clips shorter than min_frames",
    "clip_too_long": "clips longer than max_frames",
    "subclip_too_short": "timed captions whose crop is shorter than min_frames",
    "subclip_too_long": "timed captions whose crop is longer than max_frames",
    "caption_nan_time": "timed captions whose NaN end time leaves an empty crop",
    "duplicate_split_id": "ids listed more than once in the split file",
}


@dataclass(frozen=True)
class Clip:
    """A stretch [start, end) of the feature file `source_id` with the captions that describe it.

    Whole clips have id == source_id; a sub-clip made from a timed caption has id "<source_id>:<line>"
    (the caption's line in texts/<source_id>.txt), so ids are unique and lead back to the file.
    """

    id: str
    source_id: str
    start: int
    end: int
    captions: tuple[Caption, ...] = ()

    @property
    def length(self) -> int:
        return self.end - self.start

    @property
    def is_subclip(self) -> bool:
        return self.id != self.source_id


class ClipSet(Sequence[Clip]):
    """The clips of one split, with the counts of what was skipped on the way (reason -> count)."""

    def __init__(self, split: str, clips: Sequence[Clip], skipped: dict[str, int], clamped_crops: int = 0):
        self.split = split
        self.clips: tuple[Clip, ...] = tuple(clips)
        self.skipped: dict[str, int] = dict(skipped)
        self.clamped_crops = clamped_crops  # crops ending past the clip by <= crop_overrun_frames, cut there

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index):  # type: ignore[override]
        return self.clips[index]

    def __iter__(self) -> Iterator[Clip]:
        return iter(self.clips)

    def report(self) -> str:
        return _format_report(f"split {self.split!r}: {len(self.clips)} clips", self.skipped, self.clamped_crops)


def _format_report(head: str, skipped: dict[str, int], clamped: int) -> str:
    parts = [f"{count} {SKIP_REASONS.get(reason, reason)}" for reason, count in sorted(skipped.items()) if count]
    text = head + ("; skipped " + ", ".join(parts) if parts else "; nothing skipped")
    if clamped:
        text += f"; {clamped} crops ending up to the overrun tolerance past their clip were cut at its end"
    return text


def read_npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of a .npy file, read from its header without loading the array."""
    try:
        with open(path, "rb") as handle:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
    except FileNotFoundError:
        raise DataError("file is missing", path) from None
    except (ValueError, OSError) as error:
        raise DataError(f"not a readable .npy file ({error})", path) from None
    return tuple(shape), np.dtype(dtype)


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError("file is missing", path) from None
    except (ValueError, OSError) as error:
        raise DataError(f"not a readable .npy file ({error})", path) from None


def _check_finite(array: np.ndarray, path: Path, what: str) -> None:
    finite = np.isfinite(array)
    if not finite.all():
        first = tuple(int(i) for i in np.argwhere(~finite)[0])
        count = int((~finite).sum())
        raise DataError(f"{count} NaN/inf values in {what}, the first at index {first}", path)


class HumanML3DReader:
    """Reads one data set in the HumanML3D layout.

    skeleton: "t2m", "kit", a Skeleton, or None to detect it from the feature dim (263 -> t2m, 251 -> kit).
    mean_path, std_path: statistics to use instead of root/Mean.npy, root/Std.npy (for a folder that has
        none, e.g. normalising a small real set with the full HumanML3D statistics).
    cache: keep every feature file read in memory (per process; DataLoader workers each hold their own).
    crop_overrun_frames: a timed caption may end this many frames past its clip (the features are one
        frame shorter than the joints they came from, so a caption ending with the clip lands one frame
        past it); its crop is cut at the clip's end and counted. A crop further out is an error.
    """

    def __init__(
        self,
        root: str | Path,
        skeleton: str | Skeleton | None = None,
        *,
        mean_path: str | Path | None = None,
        std_path: str | Path | None = None,
        cache: bool = False,
        crop_overrun_frames: int = 1,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError("data folder does not exist", self.root)
        self.features_dir = self.root / "new_joint_vecs"
        self.joints_dir = self.root / "new_joints"
        self.texts_dir = self.root / "texts"
        self.mean_path = Path(mean_path) if mean_path is not None else self.root / "Mean.npy"
        self.std_path = Path(std_path) if std_path is not None else self.root / "Std.npy"
        self.cache = cache
        if crop_overrun_frames < 0:
            raise ValueError(f"crop_overrun_frames must be >= 0, got {crop_overrun_frames}")
        self.crop_overrun_frames = crop_overrun_frames
        self.skeleton = get_skeleton(skeleton) if skeleton is not None else self._detect_skeleton()
        self._features_cache: dict[str, np.ndarray] = {}
        self._mean_std: tuple[np.ndarray, np.ndarray] | None = None
        self._skipped: Counter[str] = Counter()
        self._clamped = 0

    # ----------------------------------------------------------------- layout

    @property
    def feature_dim(self) -> int:
        return self.skeleton.feature_dim

    @property
    def fps(self) -> float:
        return self.skeleton.fps

    def _detect_skeleton(self) -> Skeleton:
        if not self.features_dir.is_dir():
            raise DataError("feature folder new_joint_vecs/ is missing", self.features_dir)
        names = [entry.name for entry in self.features_dir.iterdir() if entry.name.endswith(".npy")]
        if not names:
            raise DataError("feature folder has no .npy files", self.features_dir)
        first = self.features_dir / min(names)
        shape, _ = read_npy_header(first)
        by_dim = {s.feature_dim: s for s in SKELETONS.values()}
        if len(shape) != 2 or shape[1] not in by_dim:
            expected = ", ".join(f"{dim} ({s.name})" for dim, s in sorted(by_dim.items()))
            raise DataError(f"features of shape {shape} match no skeleton: expected (T, D) with D in {expected}", first)
        return by_dim[shape[1]]

    def feature_path(self, source_id: str) -> Path:
        return self.features_dir / f"{source_id}.npy"

    def joints_path(self, source_id: str) -> Path:
        return self.joints_dir / f"{source_id}.npy"

    def text_path(self, source_id: str) -> Path:
        return self.texts_dir / f"{source_id}.txt"

    def split_path(self, split: str) -> Path:
        return self.root / f"{split}.txt"

    def available_splits(self) -> list[str]:
        """Names of the split files in the root (train, val, test, train_val, all, ...)."""
        return sorted(path.stem for path in self.root.glob("*.txt"))

    # ----------------------------------------------------------------- splits and clips

    def _read_split(self, split: str) -> tuple[list[tuple[str, int]], int]:
        """(id, line) pairs of a split file in order, first occurrences only, and the duplicate count."""
        path = self.split_path(split)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            available = ", ".join(self.available_splits()) or "none"
            raise DataError(f"split file is missing (split files here: {available})", path) from None
        seen: set[str] = set()
        entries: list[tuple[str, int]] = []
        duplicates = 0
        for number, line in enumerate(lines, start=1):
            clip_id = line.strip()
            if not clip_id:
                continue
            if "/" in clip_id or "\\" in clip_id or clip_id in (".", "..") or any(c.isspace() for c in clip_id):
                raise DataError(f"{clip_id!r} is not a clip id (expected one file stem per line)", path, number)
            if clip_id in seen:
                duplicates += 1
                continue
            seen.add(clip_id)
            entries.append((clip_id, number))
        if not entries:
            raise DataError("split file lists no clip ids", path)
        return entries, duplicates

    def split_ids(self, split: str) -> list[str]:
        """The ids of a split file, in file order, each once."""
        return [clip_id for clip_id, _ in self._read_split(split)[0]]

    def _source_frames(self, clip_id: str, split_file: Path, line: int) -> int:
        path = self.feature_path(clip_id)
        if not path.is_file():
            raise DataError(f"clip {clip_id!r} is listed but its features {path} are missing", split_file, line)
        shape, dtype = read_npy_header(path)
        self._check_feature_shape(shape, dtype, path)
        return shape[0]

    def _check_feature_shape(self, shape: tuple[int, ...], dtype: np.dtype, path: Path) -> None:
        if len(shape) != 2 or shape[1] != self.feature_dim:
            raise DataError(
                f"features have shape {shape}, expected (T, {self.feature_dim}) for the {self.skeleton.name} skeleton",
                path,
            )
        if dtype.kind != "f":
            raise DataError(f"features have dtype {dtype}, expected floating point", path)
        if shape[0] == 0:
            raise DataError("features have no frames", path)

    def clips(
        self,
        split: str,
        *,
        captions: bool = True,
        min_frames: int | None = None,
        max_frames: int | None = MOMASK_MAX_FRAMES,
    ) -> ClipSet:
        """The clips of `split`, filtered and cropped as MoMask's loaders do.

        captions=False: whole files only, texts not read (VQ-VAE training needs no captions).
        min_frames: None for the skeleton's (t2m 40, kit 24); 0 keeps everything.
        max_frames: longest clip kept (inclusive); None keeps everything.
        """
        min_frames = self.skeleton.min_frames if min_frames is None else min_frames
        split_file = self.split_path(split)
        entries, duplicates = self._read_split(split)
        skipped: Counter[str] = Counter()
        if duplicates:
            skipped["duplicate_split_id"] = duplicates
        clamped = 0
        clips: list[Clip] = []

        def fits(length: int) -> str | None:
            if length < min_frames:
                return "too_short"
            if max_frames is not None and length > max_frames:
                return "too_long"
            return None

        for clip_id, line in entries:
            frames = self._source_frames(clip_id, split_file, line)
            problem = fits(frames)
            if problem:
                skipped[f"clip_{problem}"] += 1
                continue
            if not captions:
                clips.append(Clip(clip_id, clip_id, 0, frames))
                continue
            text_path = self.text_path(clip_id)
            whole_captions: list[Caption] = []
            for caption in read_captions(text_path):
                if caption.whole_clip:
                    whole_captions.append(caption)
                    continue
                start, end = caption.frame_range(self.fps)
                if caption.nan_time and start >= end:
                    skipped["caption_nan_time"] += 1
                    continue
                if start >= frames or end > frames + self.crop_overrun_frames:
                    raise DataError(
                        f"caption time {caption.start:g}-{caption.end:g} s (frames {start}-{end} at "
                        f"{self.fps:g} fps) lies outside the clip's {frames} frames",
                        text_path,
                        caption.line,
                    )
                if end > frames:
                    end = frames
                    clamped += 1
                problem = fits(end - start)
                if problem:
                    skipped[f"subclip_{problem}"] += 1
                    continue
                clips.append(Clip(f"{clip_id}:{caption.line}", clip_id, start, end, (caption,)))
            if whole_captions:
                clips.append(Clip(clip_id, clip_id, 0, frames, tuple(whole_captions)))

        weights = read_weights(self.root, split)
        if weights:  # a merged folder's sampling weights (training.data.mix)
            clips = [clip for clip in clips for _ in range(weights.get(clip.source_id, 1))]
        result = ClipSet(split, clips, skipped, clamped)
        self._skipped.update(skipped)
        self._clamped += clamped
        if sum(skipped.values()) or clamped:
            logger.warning("%s: %s", self.root, result.report())
        if not clips:
            raise DataError(f"no clip of split {split!r} is left after filtering ({result.report()})", split_file)
        return result

    @property
    def skipped(self) -> dict[str, int]:
        """What every `clips()` call of this reader skipped so far: reason -> count (see SKIP_REASONS)."""
        return dict(self._skipped)

    def report(self) -> str:
        return _format_report(f"{self.root} ({self.skeleton.name})", dict(self._skipped), self._clamped)

    # ----------------------------------------------------------------- arrays

    def _source_features(self, source_id: str) -> np.ndarray:
        cached = self._features_cache.get(source_id)
        if cached is not None:
            return cached
        path = self.feature_path(source_id)
        array = _load_npy(path)
        self._check_feature_shape(array.shape, array.dtype, path)
        _check_finite(array, path, "features")
        array = np.ascontiguousarray(array, dtype=np.float32)
        if self.cache:
            array.setflags(write=False)  # shared by every caller
            self._features_cache[source_id] = array
        return array

    def features(self, clip: Clip) -> np.ndarray:
        """(clip.length, D) float32 raw (unnormalised) features of a clip."""
        array = self._source_features(clip.source_id)
        if clip.end > len(array):
            raise DataError(
                f"has {len(array)} frames, fewer than clip {clip.id!r} needs ({clip.end})",
                self.feature_path(clip.source_id),
            )
        return array[clip.start : clip.end]

    def joints(self, clip: Clip) -> np.ndarray:
        """(clip.length, J, 3) float32 joint positions of a clip, from new_joints/."""
        path = self.joints_path(clip.source_id)
        array = _load_npy(path)
        frames = read_npy_header(self.feature_path(clip.source_id))[0][0]
        expected = (frames, self.skeleton.num_joints, 3)
        if array.shape != expected:
            raise DataError(
                f"joints have shape {array.shape}, expected {expected} (as many frames as the features)", path
            )
        _check_finite(array, path, "joints")
        return np.asarray(array[clip.start : clip.end], dtype=np.float32)

    def captions(self, source_id: str) -> list[Caption]:
        """Every caption of texts/<source_id>.txt, timed or not."""
        return read_captions(self.text_path(source_id))

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        """(D,), (D,) float32 Mean and Std, checked: right shape, finite, Std > 0."""
        if self._mean_std is None:
            arrays = []
            for name, path in (("Mean", self.mean_path), ("Std", self.std_path)):
                array = _load_npy(path)
                if array.shape != (self.feature_dim,):
                    raise DataError(
                        f"{name} has shape {array.shape}, expected ({self.feature_dim},) for the "
                        f"{self.skeleton.name} skeleton",
                        path,
                    )
                _check_finite(array, path, name)
                arrays.append(np.asarray(array, dtype=np.float32))
            mean, std = arrays
            bad = np.flatnonzero(std <= 0)
            if bad.size:
                raise DataError(f"Std is <= 0 in {bad.size} dims (the first is dim {int(bad[0])})", self.std_path)
            self._mean_std = (mean, std)
        return self._mean_std

    def normalizer(self, feature_bias: float = 1.0):
        """A backend.motion.normalize.Normalizer from the checked Mean/Std.

        feature_bias 1 normalises with the statistics as they are (what T2M-GPT and MoMask load);
        T2M's / LaMP's training weighting divides the root and foot-contact std by 5 (feature_bias=5).
        """
        from backend.motion.normalize import Normalizer

        mean, std = self.mean_std()
        return Normalizer.from_statistics(mean, std, self.skeleton, feature_bias=feature_bias)
