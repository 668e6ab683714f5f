"""Text-to-motion metrics against hand-computed values on tiny inputs."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import linalg

from training.eval.t2m_metrics import (
    T2MReport,
    diversity,
    diversity_protocol,
    euclidean_distances,
    evaluate_t2m,
    fid,
    frechet_distance,
    interval,
    multimodality,
    multimodality_per_text,
    pair_indices,
    r_precision,
)


# the reference functions (HumanML3D / MoMask utils/metrics.py), from their formulas, with the pair
# indices they draw (np.random.choice(n, pairs, replace=False), twice) passed in
def reference_diversity(activation, first_indices, second_indices):
    assert activation.ndim == 2 and activation.shape[0] > len(first_indices)
    return linalg.norm(activation[first_indices] - activation[second_indices], axis=1).mean()


def reference_multimodality(activation, first_dices, second_dices):
    assert activation.ndim == 3 and activation.shape[1] > len(first_dices)
    return linalg.norm(activation[:, first_dices] - activation[:, second_dices], axis=2).mean()


def test_fid_of_a_set_with_itself_is_zero_and_shifts_add_their_square():
    x = np.random.default_rng(0).normal(size=(500, 8))
    assert fid(x, x) == pytest.approx(0.0, abs=1e-6)
    shift = np.zeros(8)
    shift[3] = 2.0
    assert fid(x, x + shift) == pytest.approx(4.0, abs=1e-6)


def test_frechet_distance_of_one_dimensional_gaussians():
    # N(0, 1) vs N(2, 4): (0 - 2)^2 + 1 + 4 - 2 sqrt(1 * 4) = 5
    assert frechet_distance(np.array([0.0]), np.array([[1.0]]), np.array([2.0]), np.array([[4.0]])) == pytest.approx(
        5.0
    )


def test_frechet_distance_survives_singular_covariances():
    x = np.random.default_rng(1).normal(size=(5, 16))  # 5 samples in 16 dims: rank-deficient covariance
    value = fid(x, x[::-1] + 0.1)
    assert math.isfinite(value) and value >= 0


def test_r_precision_of_perfectly_matched_embeddings_is_one():
    text = np.eye(64)[:, :64] * 3.0
    figures = r_precision(text, text.copy())
    assert figures == {"top1": 1.0, "top2": 1.0, "top3": 1.0, "mm_dist": 0.0}


def _circle(angles):
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def test_r_precision_of_a_pairing_shifted_by_one():
    # 32 texts on a circle, a step apart; motion j sits a little past text j - 1, so text i's nearest
    # motion is motion i + 1 (0.1 steps away), then its own (0.9), then motion i + 2 (1.1): no ties
    step = 2 * math.pi / 32
    text = _circle(step * np.arange(32))
    motion = _circle(step * (np.arange(32) - 1 + 0.1))
    figures = r_precision(text, motion)
    assert figures["top1"] == 0.0 and figures["top2"] == 1.0 and figures["top3"] == 1.0
    assert figures["mm_dist"] == pytest.approx(2 * math.sin(0.9 * step / 2))


def test_r_precision_ranks_ties_by_index():
    text = np.eye(32)
    motion = np.roll(text, 1, axis=0)  # text i: motion i + 1 at 0, all others (its own too) tie at sqrt 2
    figures = r_precision(text, motion)
    # text i's own motion comes after motion i + 1 and the tied motions of lower index: only text 0
    # (after motion 1) is within the top 2, texts 0 and 1 within the top 3
    assert figures["top1"] == 0.0 and figures["top2"] == 1 / 32 and figures["top3"] == 2 / 32
    assert figures["mm_dist"] == pytest.approx(math.sqrt(2))


def test_r_precision_of_identical_motion_embeddings_is_k_over_32():
    rng = np.random.default_rng(0)
    text = rng.normal(size=(320, 16))
    motion = np.repeat(rng.normal(size=(1, 16)), 320, axis=0)  # every motion the same: all tie
    figures = r_precision(text, motion)
    assert (figures["top1"], figures["top2"], figures["top3"]) == (1 / 32, 2 / 32, 3 / 32)
    assert (figures["top1"], figures["top2"], figures["top3"]) == (0.03125, 0.0625, 0.09375)


def test_r_precision_drops_the_partial_batch_and_needs_a_full_one():
    rng = np.random.default_rng(3)
    text, motion = rng.normal(size=(40, 8)), rng.normal(size=(40, 8))
    assert r_precision(text, motion) == r_precision(text[:32], motion[:32])  # only the first 32 rows count
    with pytest.raises(ValueError, match="at least 32"):
        r_precision(np.eye(10), np.eye(10))


def test_euclidean_distances_and_interval():
    a = np.array([[0.0, 0.0], [3.0, 4.0]])
    assert np.allclose(euclidean_distances(a, a), [[0, 5], [5, 0]])
    mean, half = interval([1.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(1.96 * 1.0 / math.sqrt(2))
    assert interval([5.0]) == [5.0, 0.0]


def test_diversity_and_multimodality_of_gaussians():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 64))
    # the distance of two independent N(0, I_64) points concentrates at sqrt(2 * 64)
    assert diversity(x, 300, np.random.default_rng(1)) == pytest.approx(math.sqrt(128), rel=0.03)
    assert diversity(np.ones((50, 4)), 30, np.random.default_rng(1)) == 0.0
    same = np.repeat(rng.normal(size=(10, 1, 8)), 5, axis=1)
    assert multimodality(same, 4, np.random.default_rng(2)) == 0.0
    spread = rng.normal(size=(200, 30, 64))
    assert multimodality(spread, 10, np.random.default_rng(2)) == pytest.approx(math.sqrt(128), rel=0.03)


def test_diversity_equals_the_reference_on_the_same_pairs():
    x = np.random.default_rng(4).normal(size=(500, 32))
    np.random.seed(11)  # the reference draws with the global generator
    first, second = np.random.choice(500, 300, replace=False), np.random.choice(500, 300, replace=False)
    expected = reference_diversity(x, first, second)
    assert diversity(x, indices=(first, second)) == pytest.approx(expected, abs=1e-6)
    # drawn with an rng: the reference's draw, two independent draws without replacement
    first, second = pair_indices(500, 300, np.random.default_rng(5))
    assert len(set(first)) == len(set(second)) == 300 and not np.array_equal(first, second)
    assert diversity(x, 300, np.random.default_rng(5)) == pytest.approx(reference_diversity(x, first, second), abs=1e-6)


def test_multimodality_equals_the_reference_on_the_same_pairs():
    x = np.random.default_rng(6).normal(size=(100, 30, 32))
    np.random.seed(12)
    first, second = np.random.choice(30, 10, replace=False), np.random.choice(30, 10, replace=False)
    expected = reference_multimodality(x, first, second)
    assert multimodality(x, indices=(first, second)) == pytest.approx(expected, abs=1e-6)
    first, second = pair_indices(30, 10, np.random.default_rng(7))
    assert multimodality(x, 10, np.random.default_rng(7)) == pytest.approx(
        reference_multimodality(x, first, second), abs=1e-6
    )
    per_text = multimodality_per_text(x, 10, np.random.default_rng(7))
    assert per_text.shape == (100,)
    assert per_text.mean() == pytest.approx(multimodality(x, 10, np.random.default_rng(7)))


def test_multimodality_refuses_as_many_pairs_as_generations():
    x = np.random.default_rng(8).normal(size=(4, 10, 8))
    for pairs in (10, 11):
        with pytest.raises(ValueError, match="more generations per text than pairs"):
            multimodality(x, pairs, np.random.default_rng(0))
    with pytest.raises(ValueError, match="more generations per text than pairs"):
        multimodality(x, indices=(np.arange(10), np.arange(10)))
    assert multimodality(x, 9, np.random.default_rng(0)) > 0.0
    # the evaluation refuses before it generates anything (the model is never touched)
    stub = SimpleNamespace(model=None, vqvae=None, lamp=None)
    with pytest.raises(ValueError, match="more generations than pairs"):
        evaluate_t2m(stub, dataset=None, mm_texts=4, mm_generations=10, mm_pairs=10)
    with pytest.raises(ValueError, match="more generations than pairs"):
        evaluate_t2m(stub, dataset=None, mm_texts=4, mm_generations=3)  # the default 10 pairs


def test_diversity_uses_the_references_pair_count_and_marks_small_sets():
    assert diversity_protocol(1000) == (300, True) and diversity_protocol(301) == (300, True)
    assert diversity_protocol(300) == (100, True) and diversity_protocol(101) == (100, True)
    assert diversity_protocol(100) == (100, False) and diversity_protocol(40) == (40, False)
    x = np.random.default_rng(9).normal(size=(40, 8))
    value = diversity(x, rng=np.random.default_rng(1))  # the protocol's count, here all 40 items
    first, second = pair_indices(40, 40, np.random.default_rng(1))
    assert value == pytest.approx(float(np.linalg.norm(x[first] - x[second], axis=1).mean()))


def _report(prompts: int, comparable: bool) -> T2MReport:
    row = {name: [0.5, 0.01] for name in ("top1", "top2", "top3", "fid", "mm_dist", "diversity", "multimodality")}
    settings = {
        "attention": "causal",
        "guidance": 4.0,
        "iterations": 10,
        "diversity_pairs": min(prompts, 100),
        "diversity_comparable": comparable,
        "multimodality": {"computed": "once per evaluation", "texts": 100, "generations": 30, "pairs": 10},
    }
    return T2MReport(figures={"generated": row, "ground_truth": row, "settings": settings}, repeats=2, prompts=prompts)


def test_the_markdown_marks_a_diversity_that_is_not_comparable():
    text = _report(64, comparable=False).markdown()
    assert "0.500±0.010†" in text and "† Diversity from 64 pairs of 64 motions: not comparable" in text
    assert "MModality: computed once (not per repeat), 100 prompts x 30 generations, 10 pairs each" in text
    text = _report(256, comparable=True).markdown()
    assert "†" not in text


def test_finishing_a_decoded_clip_keeps_its_length_and_makes_its_bones_rigid():
    import torch

    from backend.generation import GeneratedMotion, features_of
    from backend.motion.features import bone_lengths, feature_layout, joints_from_features
    from backend.motion.normalize import Normalizer
    from backend.motion.synthetic import random_motion
    from training.eval.t2m_metrics import finish_generated

    # decoded-like features: a clip's, with the root-relative positions stretched frame by frame,
    # so the recovered bones vary by a few centimetres as the model's do
    features = features_of(random_motion("t2m", 48, seed=3))
    positions = feature_layout("t2m").positions
    features[:, positions] *= 1 + 0.06 * np.sin(np.arange(48) / 2.0)[:, None]
    assert np.ptp(bone_lengths(joints_from_features(features))[:, 1:], axis=0).max() > 0.01
    normalizer = Normalizer(np.full(263, 0.1), np.full(263, 2.0))
    motion = torch.zeros(2, 56, 263)
    motion[0, :48] = torch.from_numpy(normalizer.normalize(features)).float()
    motion[1, :40] = motion[0, :40]
    decoded = GeneratedMotion(motion=motion, frames=torch.tensor([48, 40]), codes=None)
    for foot_lock in (True, False):
        finished = finish_generated(decoded, normalizer, "t2m", foot_lock=foot_lock)
        assert finished.motion.shape == (2, 56, 263) and finished.frames.tolist() == [48, 40]
        assert float(finished.motion[0, 48:].abs().max()) == 0.0 and float(finished.motion[1, 40:].abs().max()) == 0.0
        for row, frames in enumerate((48, 40)):
            assert finished.joints[row].shape == (frames, 22, 3) and finished.contacts[row].shape == (frames, 4)
            assert np.ptp(bone_lengths(finished.joints[row])[:, 1:], axis=0).max() < 1e-3  # within 1 mm
            again = joints_from_features(normalizer.denormalize(finished.motion[row, :frames].numpy().astype(float)))
            assert np.ptp(bone_lengths(again)[:, 1:], axis=0).max() < 1e-3
            # the features describe the finished joints (up to where recovery puts the clip)
            assert np.allclose(again[:, 1:] - again[:, :1], _turned(finished.joints[row], again), atol=1e-3)


def _turned(joints: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Root-relative joints (T, 21, 3) of `joints` turned about +Y onto `reference`'s first frame
    (features start a clip facing +Z at the origin)."""
    relative, target = joints[:, 1:] - joints[:, :1], reference[:, 1:] - reference[:, :1]
    a = np.arctan2(relative[0, :, 0], relative[0, :, 2]) - np.arctan2(target[0, :, 0], target[0, :, 2])
    angle = -np.angle(np.mean(np.exp(1j * a)))
    c, s = np.cos(angle), np.sin(angle)
    turned = relative.copy()
    turned[..., 0], turned[..., 2] = (
        c * relative[..., 0] + s * relative[..., 2],
        -s * relative[..., 0] + c * relative[..., 2],
    )
    return turned


def test_the_foot_lock_effect_is_the_paired_difference_and_the_issues_criterion():
    from training.eval.t2m_metrics import foot_lock_effect, paired_difference

    lock = {"fid": [0.050, 0.052, 0.048], "top1": [0.60, 0.62, 0.61], "top3": [0.90, 0.91, 0.92]}
    free = {"fid": [0.049, 0.050, 0.049], "top1": [0.61, 0.61, 0.62], "top3": [0.90, 0.92, 0.91]}
    diff = np.array(lock["fid"]) - np.array(free["fid"])
    assert paired_difference(lock["fid"], free["fid"]) == pytest.approx([diff.mean(), 1.96 * diff.std() / math.sqrt(3)])
    effect = foot_lock_effect(lock, free)
    assert effect["fid"] == pytest.approx(paired_difference(lock["fid"], free["fid"]))
    assert effect["fid_relative"] == pytest.approx(diff.mean() / np.mean(free["fid"]))
    assert effect["passes"] is True and effect["repeats"] == 3
    # FID clearly higher by more than 10%: fails; by less than 10%, beyond noise: passes
    worse = {**lock, "fid": [0.060, 0.061, 0.060]}
    assert foot_lock_effect(worse, free)["fid_not_worse"] is False and foot_lock_effect(worse, free)["passes"] is False
    slightly = {**lock, "fid": [0.0530, 0.0541, 0.0530]}
    assert foot_lock_effect(slightly, free)["fid_not_worse"] is True
    # top-3 lower beyond noise fails; top-1 is reported, not judged
    lower = {**lock, "top3": [0.80, 0.81, 0.80]}
    assert foot_lock_effect(lower, free)["top3_not_worse"] is False and foot_lock_effect(lower, free)["passes"] is False
    top1 = foot_lock_effect({**lock, "top1": [0.50, 0.51, 0.50]}, free)
    assert top1["top1_not_worse"] is False and top1["passes"] is True and top1["judged"] == ["fid", "top3"]
    assert effect["per_repeat"]["fid"] == {"lock": lock["fid"], "no_lock": free["fid"]}
    # one repeat: no interval, no verdict
    assert foot_lock_effect({k: v[:1] for k, v in lock.items()}, {k: v[:1] for k, v in free.items()})["passes"] is None
    with pytest.raises(ValueError, match="as many"):
        paired_difference([1.0], [1.0, 2.0])
