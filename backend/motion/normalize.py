"""Feature normalisation with a data set's Mean and Std, as HumanML3D and its followers do it.

`mean_std` computes the statistics as HumanML3D's `cal_mean_variance`: per-dimension mean; per-dimension
std, then replaced by its average within each block (root rotation velocity, root XZ velocity, root
height, positions, rotations, velocities, foot contacts), so that every dimension of a block is
weighted alike. Clips containing NaN are skipped (with a warning counting them), as upstream does.

Where the root and foot-contact down-weighting belongs: in the *loaded* normaliser, not in the saved
Std. HumanML3D's published Std.npy (../shared/data/humanml3d_ref) is the plain grouped statistic: its
foot-contact std 0.356 is sqrt(p (1 - p)) of the contact mean p = 0.85, and its root-height std 0.154 m
is a plausible height spread, neither divided by 5. The training code of T2M / T2M-GPT / LaMP divides
Std[0:4] and the four contact dims by `feature_bias` = 5 when it builds its loader (T2M saves that
modified copy into the model's meta folder, which is what the evaluators then load). So the data layout
keeps HumanML3D's statistics, and a model records the normaliser it was trained with:
`Normalizer.from_statistics(mean, std, skeleton, feature_bias=5.0)` for training stages, and
`feature_bias=1.0` for the plain statistic. Dividing the std by 5 multiplies those dims by 5 after
normalisation, which weights them 5x in an L1/L2 reconstruction loss.

A block whose std is (numerically) zero, e.g. foot contacts in a corpus of idle motion only, gets std 1
so normalising only centres it instead of dividing by zero.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.files import atomic_save_npy
from backend.motion.features import FeatureLayout
from backend.motion.skeleton import Skeleton, get_skeleton

# T2M's `feat_bias`: how much the root and foot-contact dims are up-weighted in training.
DEFAULT_FEATURE_BIAS = 5.0
# Below this a std is treated as zero.
MIN_STD = 1e-8


def mean_std(clips: Iterable[np.ndarray], skeleton: str | Skeleton = "t2m") -> tuple[np.ndarray, np.ndarray]:
    """(D,) Mean and (D,) grouped Std over all frames of clips, each (T_i, D); HumanML3D's recipe."""
    skel = get_skeleton(skeleton)
    layout = FeatureLayout(skel.num_joints)
    # Streamed sums (shifted by the first clip's mean, for precision) so memory stays flat however
    # many clips there are.
    count, skipped = 0, 0
    shift = total = total_sq = None
    for index, clip in enumerate(clips):
        clip = np.asarray(clip, dtype=np.float64)
        if clip.ndim != 2 or clip.shape[1] != layout.dim:
            raise ValueError(f"clip {index}: expected shape (T, {layout.dim}), got {clip.shape}")
        if np.isnan(clip).any():
            skipped += 1
            continue
        if shift is None:
            shift = clip.mean(axis=0)
            total = np.zeros(layout.dim)
            total_sq = np.zeros(layout.dim)
        centred = clip - shift
        total += centred.sum(axis=0)
        total_sq += np.square(centred).sum(axis=0)
        count += len(clip)
    if skipped:
        warnings.warn(f"mean_std: skipped {skipped} clip(s) containing NaN", stacklevel=2)
    if count == 0:
        raise ValueError("mean_std: no clips without NaN to compute statistics from")
    centred_mean = total / count
    mean = shift + centred_mean
    std = np.sqrt(np.maximum(total_sq / count - np.square(centred_mean), 0.0))
    for block in layout.blocks():
        std[block] = std[block].mean()
    return mean, std


def downweight_std(
    std: np.ndarray, skeleton: str | Skeleton = "t2m", feature_bias: float = DEFAULT_FEATURE_BIAS
) -> np.ndarray:
    """(D,) std with the root dims 0:4 and the foot-contact dims divided by feature_bias."""
    skel = get_skeleton(skeleton)
    layout = FeatureLayout(skel.num_joints)
    if feature_bias <= 0:
        raise ValueError(f"feature_bias must be positive, got {feature_bias}")
    std = np.array(std, dtype=np.float64)
    std[layout.root] /= feature_bias
    std[layout.foot_contacts] /= feature_bias
    return std


@dataclass(frozen=True)
class Normalizer:
    """x_normalised = (x - mean) / std over the last axis. `std` is the effective (used) std."""

    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=np.float64)
        std = np.asarray(self.std, dtype=np.float64)
        if mean.ndim != 1 or std.shape != mean.shape:
            raise ValueError(f"mean and std must be (D,) of the same D, got {mean.shape} and {std.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
            raise ValueError("mean and std must be finite")
        if np.any(std < 0):
            raise ValueError("std must be non-negative")
        std = np.where(std < MIN_STD, 1.0, std)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @classmethod
    def from_statistics(
        cls, mean: np.ndarray, std: np.ndarray, skeleton: str | Skeleton = "t2m", feature_bias: float = 1.0
    ) -> "Normalizer":
        """A normaliser from a data set's Mean/Std; feature_bias 5 gives the training weighting."""
        skel = get_skeleton(skeleton)
        mean = np.asarray(mean, dtype=np.float64)
        std = np.asarray(std, dtype=np.float64)
        if mean.shape != (skel.feature_dim,) or std.shape != (skel.feature_dim,):
            raise ValueError(
                f"Mean/Std must have shape ({skel.feature_dim},) for skeleton {skel.name!r}, got {mean.shape} and {std.shape}"
            )
        # zero std is guarded before dividing, so a constant block stays "centre only"
        std = np.where(std < MIN_STD, 1.0, std)
        return cls(mean, downweight_std(std, skel, feature_bias) if feature_bias != 1.0 else std)

    @classmethod
    def from_files(
        cls,
        mean_path: str | os.PathLike,
        std_path: str | os.PathLike,
        skeleton: str | Skeleton = "t2m",
        feature_bias: float = 1.0,
    ) -> "Normalizer":
        """Load Mean.npy / Std.npy; errors name the file."""
        arrays = []
        for path in (Path(mean_path), Path(std_path)):
            try:
                array = np.load(path)
            except FileNotFoundError:
                raise ValueError(f"{path}: file not found") from None
            except (OSError, ValueError) as error:
                raise ValueError(f"{path}: not a readable .npy file ({error})") from None
            skel = get_skeleton(skeleton)
            if array.shape != (skel.feature_dim,):
                raise ValueError(
                    f"{path}: expected shape ({skel.feature_dim},) for skeleton {skel.name!r}, got {array.shape}"
                )
            if not np.all(np.isfinite(array)):
                raise ValueError(f"{path}: contains NaN or inf")
            arrays.append(array)
        return cls.from_statistics(arrays[0], arrays[1], skeleton, feature_bias)

    def _check(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.shape[-1:] != self.mean.shape:
            raise ValueError(f"expected features (..., {self.mean.shape[0]}), got {x.shape}")
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """(..., D) normalised features."""
        x = self._check(x)
        return (x - self.mean) / self.std

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        """(..., D) features from normalised ones."""
        x = self._check(x)
        return x * self.std + self.mean

    def save(self, directory: str | os.PathLike, mean_name: str = "mean.npy", std_name: str = "std.npy") -> None:
        """Write mean and the effective std as .npy files, atomically.

        Lower-case names by default, as T2M's model meta folders: these are a model's normaliser
        (possibly down-weighted), not a data set's Mean.npy / Std.npy.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name, array in ((mean_name, self.mean), (std_name, self.std)):
            atomic_save_npy(directory / name, array.astype(np.float32))
