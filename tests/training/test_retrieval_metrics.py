"""Retrieval figures (R@k, MedR, batches of 32, hits by generator key) on hand-made similarities."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

from training.eval.retrieval import (
    PairEmbeddings,
    evaluator_figures,
    first_hit_ranks,
    key_to_int,
    read_generator_keys,
    recall_figures,
    retrieval_figures,
)


def test_first_hit_ranks_and_recall():
    similarity = torch.tensor(
        [
            [0.9, 0.1, 0.0],  # own pair first: rank 1
            [0.8, 0.5, 0.9],  # own pair (column 1) third: rank 3
            [0.1, 0.9, 0.2],  # own pair second: rank 2
        ]
    )
    ranks = first_hit_ranks(similarity, torch.eye(3, dtype=torch.bool))
    assert ranks.tolist() == [1, 3, 2]
    figures = recall_figures(ranks)
    assert figures["R@1"] == pytest.approx(1 / 3) and figures["R@2"] == pytest.approx(2 / 3)
    assert figures["R@3"] == 1.0 and figures["MedR"] == 2.0
    # A looser hit rule: row 1 also accepts column 2.
    relevant = torch.eye(3, dtype=torch.bool)
    relevant[1, 2] = True
    assert first_hit_ranks(similarity, relevant).tolist() == [1, 1, 2]


def _pairs(text, motion, keys=None):
    text = F.normalize(torch.as_tensor(text, dtype=torch.float32), dim=-1)
    motion = F.normalize(torch.as_tensor(motion, dtype=torch.float32), dim=-1)
    ids = [str(i) for i in range(len(text))]
    return PairEmbeddings(text=text, motion_queries=motion[:, None, :], motion_pooled=motion, ids=ids, keys=keys)


def test_perfect_and_shuffled_embeddings():
    torch.manual_seed(0)
    x = torch.randn(70, 16)
    perfect = retrieval_figures(_pairs(x, x))
    for protocol in ("full", "b32"):
        for direction in ("t2m", "m2t"):
            assert perfect[protocol][direction]["R@1"] == 1.0 and perfect[protocol][direction]["MedR"] == 1.0
    assert perfect["batches_of_32"] == 2  # 70 pairs: two batches of 32, the rest dropped
    # Motions of another draw: no relation, so recall is near chance (1/70 full, 1/32 in batches).
    unrelated = retrieval_figures(_pairs(x, torch.randn(70, 16)))
    assert unrelated["full"]["t2m"]["R@1"] < 0.1 and unrelated["full"]["t2m"]["MedR"] > 10


def test_hits_by_generator_key():
    # Texts 0 and 1 share a key; text 0 retrieves motion 1 first.
    text = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    motion = [[0.6, 0.4, 0.0], [0.9, 0.1, 0.0], [0.0, 0.0, 1.0]]
    pairs = _pairs(text, motion, keys=["walk", "walk", "jump"])
    strict = retrieval_figures(pairs)["full"]["t2m"]
    by_key = retrieval_figures(pairs, by_key=True)["full"]["t2m"]
    assert strict["R@1"] == pytest.approx(1 / 3)  # only text 2 finds its own motion first
    assert by_key["R@1"] == 1.0


def test_evaluator_figures_on_perfect_pairs():
    torch.manual_seed(1)
    x = torch.randn(64, 8)
    figures = evaluator_figures([_pairs(x, x), _pairs(x, x)])
    assert figures["top1"] == [1.0, 0.0] and figures["top3"][0] == 1.0
    assert figures["mm_dist"][0] == pytest.approx(0.0, abs=1e-3)  # identical unit vectors


def test_generator_keys_are_read_canonically(tmp_path):
    (tmp_path / "keys").mkdir()
    actions = [{"family": "walk", "params": {"steps": 3, "direction": "forward"}}]
    (tmp_path / "keys" / "000001.json").write_text(json.dumps({"actions": actions, "seed": 1}))
    reordered = [{"params": {"direction": "forward", "steps": 3}, "family": "walk"}]
    (tmp_path / "keys" / "000002.json").write_text(json.dumps({"actions": reordered, "seed": 2}))
    keys = read_generator_keys(tmp_path)
    assert keys["000001"] == keys["000002"]
    assert key_to_int(keys["000001"]) == key_to_int(keys["000002"]) >= 0
    assert read_generator_keys(tmp_path / "nowhere") is None
    (tmp_path / "keys" / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json"):
        read_generator_keys(tmp_path)
