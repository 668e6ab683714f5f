"""torch Datasets over the reader: shapes, masks, multiples of 4, MoMask's lengths, determinism."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from training.data import (
    EvalTextMotionDataset,
    HumanML3DReader,
    MotionWindowDataset,
    TextMotionDataset,
    collate_motion,
    collate_text_motion,
)


class Affine:
    """Stands in for backend's Normalizer: the datasets only call normalize()."""

    def __init__(self, mean: np.ndarray, std: np.ndarray):
        self.mean, self.std = mean, std

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std


def write_folder(root: Path, lengths: dict[str, int], dim: int = 263, captions: int = 3, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for sub in ("new_joint_vecs", "texts"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for clip_id, frames in lengths.items():
        np.save(root / "new_joint_vecs" / f"{clip_id}.npy", rng.normal(size=(frames, dim)).astype(np.float32))
        lines = [f"caption {k} of {clip_id}#caption/NOUN {k}/NUM#0.0#0.0" for k in range(captions)]
        (root / "texts" / f"{clip_id}.txt").write_text("\n".join(lines) + "\n")
    for split in ("train", "test"):
        (root / f"{split}.txt").write_text("\n".join(lengths) + "\n")
    np.save(root / "Mean.npy", rng.normal(size=dim).astype(np.float32))
    np.save(root / "Std.npy", rng.uniform(0.5, 2.0, size=dim).astype(np.float32))
    return root


LENGTHS = {"a": 40, "b": 41, "c": 63, "d": 64, "e": 150, "f": 199, "g": 230}


@pytest.fixture
def reader(tmp_path: Path) -> HumanML3DReader:
    return HumanML3DReader(write_folder(tmp_path, LENGTHS), cache=True)


@pytest.fixture
def affine(reader: HumanML3DReader) -> Affine:
    return Affine(*reader.mean_std())


def find_offset(item: dict, source: np.ndarray) -> int:
    """Offset at which the item's valid frames sit in the (normalised) source; fails if nowhere."""
    length = item["length"]
    window = item["motion"][:length].numpy()
    for offset in range(len(source) - length + 1):
        if np.allclose(source[offset : offset + length], window, atol=1e-5):
            return offset
    raise AssertionError(f"item {item['id']} is not a slice of its clip")


def test_motion_windows(reader: HumanML3DReader, affine: Affine):
    dataset = MotionWindowDataset(reader, "train", window=64, seed=3, normalizer=affine)
    assert len(dataset) == len(LENGTHS)  # whole files, none too long for VQ training
    expected_lengths = {"a": 40, "b": 40, "c": 60, "d": 64, "e": 64, "f": 64, "g": 64}
    for index in range(len(dataset)):
        item = dataset[index]
        assert item["motion"].shape == (64, 263) and item["motion"].dtype == torch.float32
        assert item["mask"].dtype == torch.bool and item["mask"].sum() == item["length"]
        assert item["mask"][: item["length"]].all()
        assert item["length"] == expected_lengths[item["id"]]
        assert (item["motion"][item["length"] :] == 0).all()
        source = affine.normalize(reader.features(dataset.clips[index]))
        find_offset(item, source)


def test_windows_are_deterministic_per_seed_epoch_index(reader: HumanML3DReader, affine: Affine):
    def offsets(seed: int, epoch: int, order) -> dict[str, int]:
        dataset = MotionWindowDataset(reader, "train", window=32, seed=seed, normalizer=affine)
        dataset.set_epoch(epoch)
        result = {}
        for index in order:
            item = dataset[index]
            result[item["id"]] = find_offset(item, affine.normalize(reader.features(dataset.clips[index])))
        return result

    forward = offsets(0, 0, range(len(LENGTHS)))
    assert offsets(0, 0, reversed(range(len(LENGTHS)))) == forward  # access order does not matter
    assert offsets(0, 1, range(len(LENGTHS))) != forward
    assert offsets(1, 0, range(len(LENGTHS))) != forward


def test_windows_agree_across_dataloader_workers(reader: HumanML3DReader, affine: Affine):
    dataset = MotionWindowDataset(reader, "train", window=32, seed=5, normalizer=affine)
    single = next(iter(DataLoader(dataset, batch_size=len(dataset), collate_fn=collate_motion)))
    loader = DataLoader(dataset, batch_size=2, num_workers=2, collate_fn=collate_motion)
    parallel = torch.cat([batch["motion"] for batch in loader])
    torch.testing.assert_close(parallel, single["motion"])


def test_window_must_be_a_multiple_of_four(reader: HumanML3DReader, affine: Affine):
    with pytest.raises(ValueError, match="multiple of 4"):
        MotionWindowDataset(reader, window=30, normalizer=affine)


def test_collate_trims_to_longest_multiple_of_four(reader: HumanML3DReader, affine: Affine):
    dataset = MotionWindowDataset(reader, "train", window=64, normalizer=affine)
    items = [dataset[0], dataset[2]]  # 40 and 60 frames
    batch = collate_motion(items)
    assert batch["motion"].shape == (2, 60, 263) and batch["mask"].shape == (2, 60)
    assert batch["lengths"].tolist() == [40, 60] and batch["ids"] == ["a", "c"]
    assert batch["mask"].sum(1).tolist() == [40, 60]
    torch.testing.assert_close(batch["motion"][0, :40], items[0]["motion"][:40])
    assert (batch["motion"][0, 40:] == 0).all()
    assert collate_motion(items, pad_to=64)["motion"].shape == (2, 64, 263)
    with pytest.raises(ValueError, match="shorter than the longest"):
        collate_motion(items, pad_to=52)


def test_text_motion_items(reader: HumanML3DReader, affine: Affine):
    dataset = TextMotionDataset(reader, "train", seed=0, normalizer=affine)
    assert [c.id for c in dataset.clips] == ["a", "b", "c", "d", "e", "f"]  # g has >= 200 frames
    assert dataset.skipped == {"clip_too_long": 1}
    lengths_seen: dict[str, set[int]] = {}
    for epoch in range(12):
        dataset.set_epoch(epoch)
        for index in range(len(dataset)):
            item = dataset[index]
            clip = dataset.clips[index]
            assert item["motion"].shape == (196, 263) and item["mask"].sum() == item["length"]
            assert item["length"] % 4 == 0 and item["length"] <= min(196, clip.length)
            assert item["text"] in [c.text for c in clip.captions]
            assert item["tokens"] == list(next(c.tokens for c in clip.captions if c.text == item["text"]))
            lengths_seen.setdefault(item["id"], set()).add(item["length"])
    # MoMask's unit-length rounding, one unit shorter some of the time
    assert lengths_seen["e"] == {148, 144} and lengths_seen["f"] == {196, 192}
    batch = collate_text_motion([dataset[0], dataset[4]])
    assert batch["texts"][0].startswith("caption") and len(batch["tokens"]) == 2
    assert batch["motion"].shape[1] == max(batch["lengths"].tolist())


def test_text_motion_captions_vary_by_epoch_and_repeat_by_seed(reader: HumanML3DReader, affine: Affine):
    def draws(seed: int, epoch: int) -> list[tuple[str, int]]:
        dataset = TextMotionDataset(reader, seed=seed, normalizer=affine)
        dataset.set_epoch(epoch)
        return [(dataset[i]["text"], dataset[i]["length"]) for i in range(len(dataset))]

    assert draws(0, 0) == draws(0, 0)
    assert draws(0, 0) != draws(0, 1) and draws(0, 0) != draws(1, 0)
    texts = {draws(0, e)[3][0] for e in range(20)}
    assert len(texts) == 3  # every caption of the clip gets drawn


def test_eval_lengths_stay_within_momask_range(reader: HumanML3DReader, affine: Affine):
    dataset = EvalTextMotionDataset(reader, seed=0, normalizer=affine)
    seen = set()
    for seed in range(30):
        repeat = dataset.with_seed(seed)
        assert repeat.clips is dataset.clips
        for index in range(len(repeat)):
            item = repeat[index]
            assert 40 <= item["length"] <= 196 and item["length"] % 4 == 0
            seen.add((item["id"], item["length"]))
    assert ("a", 40) in seen and ("a", 36) not in seen  # never below t2m's 40 frames
    assert ("f", 192) in seen and ("f", 196) in seen


def test_eval_is_deterministic_for_a_seed(reader: HumanML3DReader, affine: Affine):
    def run(seed: int):
        dataset = EvalTextMotionDataset(reader, seed=seed, normalizer=affine)
        return [
            (d["id"], d["source_id"], d["text"], d["length"], d["motion"])
            for d in map(dataset.__getitem__, range(len(dataset)))
        ]

    first, again, other = run(7), run(7), run(8)
    assert [x[:4] for x in first] == [x[:4] for x in again]
    assert all(torch.equal(x[4], y[4]) for x, y in zip(first, again))
    assert [x[:4] for x in first] != [x[:4] for x in other]
    assert [x[0] for x in first] == [x[1] for x in first]  # whole clips: id is the file


def test_eval_on_kit_uses_its_minimum(tmp_path: Path):
    reader = HumanML3DReader(write_folder(tmp_path, {"k": 24, "l": 25, "m": 23}, dim=251))
    dataset = EvalTextMotionDataset(reader, normalizer=Affine(*reader.mean_std()))
    assert [c.id for c in dataset.clips] == ["k", "l"] and dataset.skipped == {"clip_too_short": 1}
    lengths = {dataset.with_seed(s)[i]["length"] for s in range(10) for i in range(2)}
    assert lengths == {24}
    assert dataset[0]["motion"].shape == (196, 251)


def test_default_normaliser_comes_from_the_folder(reader: HumanML3DReader, affine: Affine):
    dataset = EvalTextMotionDataset(reader, seed=0)
    explicit = EvalTextMotionDataset(reader, seed=0, normalizer=reader.normalizer())
    torch.testing.assert_close(dataset[0]["motion"], explicit[0]["motion"])
    assert torch.isfinite(dataset[0]["motion"]).all()
