"""The reader and every dataset read the embedded corpus (t2m and kit) as written by training.corpus."""

from __future__ import annotations

from pathlib import Path

import pytest

from training.corpus.writer import CorpusConfig, write_corpus
from training.data import (
    EvalTextMotionDataset,
    HumanML3DReader,
    MotionWindowDataset,
    TextMotionDataset,
    collate_motion,
    collate_text_motion,
)


@pytest.fixture(scope="module", params=["t2m", "kit"])
def corpus(request, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp(f"corpus_{request.param}") / "corpus"
    write_corpus(out, CorpusConfig(motions=12, seed=0, skeleton=request.param, workers=1))
    return out


def test_corpus_reads_cleanly(corpus: Path):
    reader = HumanML3DReader(corpus)
    for split in ("train", "val", "test", "all"):
        clips = reader.clips(split)
        # every corpus clip (2 to 9.8 s) must pass MoMask's length filter: nothing may be skipped
        assert clips.skipped == {} and clips.clamped_crops == 0, clips.report()
        for clip in clips:
            assert clip.captions and reader.features(clip).shape == (clip.length, reader.feature_dim)
            assert reader.joints(clip).shape == (clip.length, reader.skeleton.num_joints, 3)
    assert len(reader.clips("all")) == 24  # 12 motions and their mirrors


def test_datasets_on_the_corpus(corpus: Path):
    reader = HumanML3DReader(corpus, cache=True)
    windows = MotionWindowDataset(reader, "all", window=64)
    batch = collate_motion([windows[i] for i in range(len(windows))])
    assert batch["motion"].shape[1] == 64 and batch["motion"].isfinite().all()
    train = TextMotionDataset(reader, "all")
    batch = collate_text_motion([train[i] for i in range(len(train))])
    assert all(text for text in batch["texts"]) and batch["motion"].isfinite().all()
    evaluation = EvalTextMotionDataset(reader, "all", seed=1)
    lengths = [evaluation[i]["length"] for i in range(len(evaluation))]
    assert all(reader.skeleton.min_frames <= n <= 196 and n % 4 == 0 for n in lengths)
