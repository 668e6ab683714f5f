"""Text-to-motion metrics against hand-computed values on tiny inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from training.eval.t2m_metrics import (
    diversity,
    euclidean_distances,
    fid,
    frechet_distance,
    interval,
    multimodality,
    r_precision,
)


def test_fid_of_a_set_with_itself_is_zero_and_shifts_add_their_square():
    x = np.random.default_rng(0).normal(size=(500, 8))
    assert fid(x, x) == pytest.approx(0.0, abs=1e-6)
    shift = np.zeros(8)
    shift[3] = 2.0
    assert fid(x, x + shift) == pytest.approx(4.0, abs=1e-6)


def test_frechet_distance_of_one_dimensional_gaussians():
    # N(0, 1) vs N(2, 4): (0 - 2)^2 + 1 + 4 - 2 sqrt(1 * 4) = 5
    assert frechet_distance(np.array([0.0]), np.array([[1.0]]), np.array([2.0]), np.array([[4.0]])) == pytest.approx(5.0)


def test_frechet_distance_survives_singular_covariances():
    x = np.random.default_rng(1).normal(size=(5, 16))  # 5 samples in 16 dims: rank-deficient covariance
    value = fid(x, x[::-1] + 0.1)
    assert math.isfinite(value) and value >= 0


def test_r_precision_of_perfectly_matched_embeddings_is_one():
    text = np.eye(64)[:, :64] * 3.0
    figures = r_precision(text, text.copy())
    assert figures == {"top1": 1.0, "top2": 1.0, "top3": 1.0, "mm_dist": 0.0}


def test_r_precision_of_a_pairing_shifted_by_one():
    text = np.eye(32)
    motion = np.roll(text, 1, axis=0)  # text i's own motion is e_(i-1); e_i itself is motion i+1
    figures = r_precision(text, motion)
    assert figures["top1"] == 0.0 and figures["top2"] == 1.0 and figures["top3"] == 1.0
    assert figures["mm_dist"] == pytest.approx(math.sqrt(2))


def test_r_precision_drops_the_partial_batch_and_needs_a_full_one():
    text = np.eye(40)
    # only the first 32 rows count; inside that batch, row 31's nearer motion (row 32) is absent, so
    # its own motion ties with all others and ranks first: 1 hit in 32
    figures = r_precision(text, np.roll(text, 1, axis=0))
    assert figures["top1"] == 1 / 32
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
