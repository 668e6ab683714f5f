"""Retimed copies of training clips (training.data.tempo) and their items in the T2M dataset."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from backend.motion.tempo import retime_features
from training.corpus.writer import CorpusConfig, write_corpus
from training.data import HumanML3DReader, TextMotionDataset, collate_text_motion
from training.data.compose import ComposedTextMotionDataset, composition_rules
from training.data.tempo import TEMPO_FAMILIES, draw_retimings


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tempo") / "corpus"
    write_corpus(out, CorpusConfig(motions=40, seed=0, workers=1))
    return out


def test_retimings_skip_gaits_fit_and_are_deterministic(corpus: Path):
    reader = HumanML3DReader(corpus)
    clips = reader.clips("train", captions=True)
    families, _ = composition_rules(corpus)
    assert any(set(families[c.source_id]) & set(TEMPO_FAMILIES) for c in clips)  # gaits are there to skip
    drawn = draw_retimings(clips, 200, seed=1, max_frames=120, max_change=0.25, families=families)
    assert len(drawn) == 200 and drawn == draw_retimings(clips, 200, 1, 120, 0.25, families)
    assert drawn != draw_retimings(clips, 200, 2, 120, 0.25, families)
    speeds = np.array([r.speed for r in drawn])
    assert speeds.min() >= 1 / 1.25 - 1e-9 and speeds.max() <= 1.25 + 1e-9
    assert (speeds < 0.95).any() and (speeds > 1.05).any()
    for retiming in drawn:
        assert not set(families[retiming.clip.source_id]) & set(TEMPO_FAMILIES)
        assert retiming.frames % 4 == 0 and 0 < retiming.frames <= 120
        # a copy is never cut short, except to whole units of 4 frames
        assert retiming.frames > retiming.clip.length / retiming.speed - 5
    # without generator keys any clip may be retimed
    assert {r.clip.source_id for r in draw_retimings(clips, 400, 0, 196, 0.25)} & {
        c.source_id for c in clips if set(families[c.source_id]) & set(TEMPO_FAMILIES)
    }


def test_bad_settings_fail_clearly(corpus: Path):
    clips = HumanML3DReader(corpus).clips("train", captions=True)
    with pytest.raises(ValueError, match="must be >= 0"):
        draw_retimings(clips, -1, 0, 196, 0.25)
    with pytest.raises(ValueError, match="max_change"):
        draw_retimings(clips, 4, 0, 196, 0.0)
    gait_only = {c.source_id: ("walk",) for c in clips}
    with pytest.raises(ValueError, match="without a gait"):
        draw_retimings(clips, 4, 0, 196, 0.25, families=gait_only)


def test_retimed_items_are_the_clip_played_at_its_speed(corpus: Path):
    reader = HumanML3DReader(corpus)
    families, held_out = composition_rules(corpus)
    plain = TextMotionDataset(reader, "train", seed=0)
    dataset = ComposedTextMotionDataset(
        reader, "train", compositions=4, retimed=6, seed=0, families=families, forbidden=held_out
    )
    assert len(dataset) == len(plain) + 4 + 6
    normalizer = reader.normalizer()
    start = len(plain) + 4
    for slot, retiming in enumerate(dataset.retimings):
        item = dataset[start + slot]
        frames = retiming.frames
        assert item["length"] == frames and int(item["mask"].sum()) == frames
        expected = normalizer.normalize(retime_features(reader.features(retiming.clip), retiming.speed)[:frames])
        np.testing.assert_allclose(item["motion"][:frames].numpy(), expected, rtol=0, atol=1e-5)
        assert item["text"] in {c.text for c in retiming.clip.captions}
        assert item["source_id"] == retiming.clip.source_id
        assert math.isclose(frames, retiming.clip.length / retiming.speed, abs_tol=5)
    batch = collate_text_motion([dataset[i] for i in range(start - 2, len(dataset))])
    assert batch["motion"].isfinite().all() and len(batch["texts"]) == 8
