"""Synthetic two-clip compositions (training.data.compose): captions, the rules on orders, and items
that are the two clips' frames one after the other."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.corpus.writer import CorpusConfig, write_corpus
from training.data import HumanML3DReader, TextMotionDataset, collate_text_motion
from training.data.compose import (
    ComposedTextMotionDataset,
    composition_rules,
    draw_compositions,
    join_captions,
)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("compose") / "corpus"
    write_corpus(out, CorpusConfig(motions=40, seed=0, workers=1))
    return out


@pytest.mark.parametrize(
    "first, second, connective, joined",
    [
        (
            "a person walks forward.",
            "A person waves with the right hand.",
            ", then ",
            "a person walks forward, then waves with the right hand.",
        ),
        ("the man jumps twice", "someone bows", " and then ", "the man jumps twice and then bows."),
        (
            "a person claps.",
            "the woman sits down.",
            ". after that, ",
            "a person claps. after that, the woman sits down.",
        ),
        ("a person claps.", "they wave.", ", then ", "a person claps. after that, they wave."),
        # no plain subject to drop: the second caption keeps its own
        (
            "a person claps.",
            "After turning left, a man squats.",
            ", then ",
            "a person claps. after that, after turning left, a man squats.",
        ),
    ],
)
def test_join_captions(first, second, connective, joined):
    assert join_captions(first, second, connective) == joined


def test_join_captions_refuses_empty():
    with pytest.raises(ValueError, match="empty caption"):
        join_captions("  ", "a person waves.", ", then ")


def test_compositions_keep_the_rules_and_are_deterministic(corpus: Path):
    reader = HumanML3DReader(corpus)
    clips = reader.clips("train", captions=True)
    families, held_out = composition_rules(corpus)
    assert families is not None and held_out  # the corpus records both
    pairs = {
        (families[c.source_id][-1], families[d.source_id][0])
        for c in clips
        for d in clips
        if c.source_id in families and d.source_id in families
    }
    forbidden = held_out + [sorted(pairs)[0]]  # one pair more, so some draws must be refused
    drawn = draw_compositions(clips, 300, seed=3, max_frames=196, families=families, forbidden=forbidden)
    assert len(drawn) == 300
    forbidden_set = {tuple(order) for order in forbidden}
    for composition in drawn:
        sequence = families[composition.first.source_id] + families[composition.second.source_id]
        assert sequence not in forbidden_set and len(sequence) <= 3
        assert all(a != b for a, b in zip(sequence, sequence[1:]))
        assert "stand" not in (sequence[0], sequence[-1])
        assert composition.length <= 196 and composition.first_frames % 4 == 0 == composition.second_frames % 4
        assert composition.first.id != composition.second.id
    again = draw_compositions(clips, 300, seed=3, max_frames=196, families=families, forbidden=forbidden)
    assert again == drawn
    assert draw_compositions(clips, 300, seed=4, max_frames=196, families=families, forbidden=forbidden) != drawn


def test_impossible_rules_fail_clearly(corpus: Path):
    reader = HumanML3DReader(corpus)
    clips = reader.clips("train", captions=True)
    families, _ = composition_rules(corpus)
    with pytest.raises(ValueError, match="no allowed composition"):
        draw_compositions(clips, 5, seed=0, max_frames=196, families=families, max_actions=1)
    with pytest.raises(ValueError, match="must be >= 0"):
        draw_compositions(clips, -1, seed=0, max_frames=196)


def test_a_dataset_without_keys_composes_freely(tmp_path: Path, corpus: Path):
    assert composition_rules(tmp_path) == (None, [])
    clips = HumanML3DReader(corpus).clips("train", captions=True)
    assert len(draw_compositions(clips, 20, seed=0, max_frames=196)) == 20


def test_composed_items_are_both_clips_in_turn(corpus: Path):
    reader = HumanML3DReader(corpus)
    families, held_out = composition_rules(corpus)
    plain = TextMotionDataset(reader, "train", seed=0)
    composed = ComposedTextMotionDataset(
        reader, "train", compositions=16, seed=0, families=families, forbidden=held_out
    )
    assert len(composed) == len(plain) + 16
    # the real clips' items are unchanged
    first = composed[0]
    assert first["text"] == plain[0]["text"] and np.array_equal(first["motion"].numpy(), plain[0]["motion"].numpy())
    normalizer = reader.normalizer()
    for index in range(len(plain), len(composed)):
        item = composed[index]
        composition = composed.compositions[index - len(plain)]
        a, b = composition.first_frames, composition.second_frames
        assert item["length"] == a + b and int(item["mask"].sum()) == a + b
        expected = np.concatenate(
            [
                normalizer.normalize(reader.features(composition.first)[:a]),
                normalizer.normalize(reader.features(composition.second)[:b]),
            ]
        )
        np.testing.assert_allclose(item["motion"][: a + b].numpy(), expected, rtol=0, atol=1e-6)
        assert not item["motion"][a + b :].any()
        assert item["text"] in {
            join_captions(c.text, d.text, composition.connective)
            for c in composition.first.captions
            for d in composition.second.captions
        }
    batch = collate_text_motion([composed[i] for i in range(len(plain) - 2, len(composed))])
    assert batch["motion"].isfinite().all() and len(batch["texts"]) == 18
