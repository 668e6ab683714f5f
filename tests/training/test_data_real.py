"""The reader and datasets on real HumanML3D-format data (../shared/data/cmu_kit14), when present."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from training.data import EvalTextMotionDataset, HumanML3DReader, MotionWindowDataset, collate_text_motion

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
CMU = SHARED / "cmu_kit14"
REF = SHARED / "humanml3d_ref"

pytestmark = pytest.mark.skipif(
    not (CMU / "all.txt").is_file() or not (REF / "Mean.npy").is_file(),
    reason="../shared/data (cmu_kit14, humanml3d_ref) is absent",
)


@pytest.fixture(scope="module")
def reader() -> HumanML3DReader:
    return HumanML3DReader(CMU, mean_path=REF / "Mean.npy", std_path=REF / "Std.npy")


@pytest.fixture(scope="module")
def manifest() -> dict[str, dict[str, str]]:
    with open(CMU / "manifest.csv", newline="") as handle:
        return {row["name"]: row for row in csv.DictReader(handle)}


def test_reads_every_real_clip(reader: HumanML3DReader, manifest):
    assert reader.skeleton.name == "t2m"
    clips = reader.clips("all")
    assert len(clips) == 14 and clips.skipped == {} and clips.clamped_crops == 0
    for clip in clips:
        row = manifest[clip.id]
        assert clip.length == int(row["frames_features"])
        assert [c.text for c in clip.captions] == [row["caption"].lower()]
        features = reader.features(clip)
        assert features.shape == (clip.length, 263) and np.isfinite(features).all()
        assert reader.joints(clip).shape == (clip.length, 22, 3)
    assert [c.id for c in reader.clips("test")] == reader.split_ids("test") and len(reader.clips("test")) == 10


def test_real_statistics_and_eval_items(reader: HumanML3DReader):
    mean, std = reader.mean_std()
    assert mean.shape == (263,) and (std > 0).all()
    normalizer = reader.normalizer()
    dataset = EvalTextMotionDataset(reader, "test", seed=0, normalizer=normalizer)
    items = [dataset[i] for i in range(len(dataset))]
    batch = collate_text_motion(items)
    assert batch["motion"].shape[0] == 10 and batch["motion"].shape[1] % 4 == 0
    assert all(40 <= n <= 196 and n % 4 == 0 for n in batch["lengths"].tolist())
    assert torch.isfinite(batch["motion"]).all()
    # normalised with HumanML3D's statistics, real motion stays within a few standard deviations
    valid = batch["motion"][batch["mask"]]
    assert valid.abs().mean() < 3.0
    windows = MotionWindowDataset(reader, "all", window=64, normalizer=normalizer)
    lengths = {windows[i]["id"]: windows[i]["length"] for i in range(len(windows))}
    assert lengths["CMU_07_09"] == 48 and lengths["CMU_07_08"] == 56 and lengths["CMU_02_09"] == 64
