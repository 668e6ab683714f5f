"""Merged data folders: every source's clips under their ids, joined splits, weights on train only."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from training.corpus.writer import CorpusConfig, write_corpus
from training.data.errors import DataError
from training.data.humanml3d import HumanML3DReader
from training.data.mix import Source, parse_source, repeat_count, write_mix


@pytest.fixture(scope="module")
def two_corpora(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    write_corpus(root / "a", CorpusConfig(motions=12, seed=0, workers=1))
    write_corpus(root / "b", CorpusConfig(motions=10, seed=1, workers=1))
    # the second folder's ids must differ from the first's: rename them as another data set would be
    b = root / "b"
    renamed = root / "real"
    for sub in ("new_joint_vecs", "new_joints", "texts", "keys"):
        (renamed / sub).mkdir(parents=True)
        for path in (b / sub).iterdir():
            shutil.copyfile(path, renamed / sub / f"r{path.name}")
    for split in ("train", "val", "test", "all"):
        ids = (b / f"{split}.txt").read_text().split()
        (renamed / f"{split}.txt").write_text("".join(f"r{i}\n" for i in ids))
    (renamed / "LICENSE-real").write_text("terms\n")
    return root / "a", renamed


def test_mix_joins_clips_splits_keys_licences_and_statistics(two_corpora, tmp_path):
    a, real = two_corpora
    write_mix([Source(a, 1.0), Source(real, 1.0)], tmp_path / "mix")
    mix = HumanML3DReader(tmp_path / "mix")
    for split in ("train", "val", "test"):
        expected = (a / f"{split}.txt").read_text().split() + (real / f"{split}.txt").read_text().split()
        assert mix.split_ids(split) == expected
    assert (tmp_path / "mix" / "licences" / "real" / "LICENSE-real").read_text() == "terms\n"
    assert (
        json.loads((tmp_path / "mix" / "heldout.json").read_text())["ids"]
        == json.loads((a / "heldout.json").read_text())["ids"]
    )
    assert len(list((tmp_path / "mix" / "keys").iterdir())) == sum(len(list((f / "keys").iterdir())) for f in (a, real))
    clip = mix.clips("train")[0]
    np.testing.assert_array_equal(mix.features(clip), HumanML3DReader(a).features(clip))
    mean, _ = mix.mean_std()
    assert mean.shape == (263,) and not np.allclose(mean, HumanML3DReader(a).mean_std()[0])


def test_weights_repeat_train_clips_only(two_corpora, tmp_path):
    a, real = two_corpora
    write_mix([Source(a, 2.5), Source(real, 1.0)], tmp_path / "mix")
    mix, plain = HumanML3DReader(tmp_path / "mix"), HumanML3DReader(a)
    train_a = [c.id for c in plain.clips("train")]
    counts = {i: [c.id for c in mix.clips("train")].count(i) for i in train_a}
    assert set(counts.values()) <= {2, 3}
    assert abs(np.mean(list(counts.values())) - 2.5) < 0.5
    assert all(counts[i] == repeat_count(plain.clips("train")[k].source_id, 2.5) for k, i in enumerate(train_a))
    real_ids = [c.id for c in HumanML3DReader(real).clips("train")]
    assert all([c.id for c in mix.clips("train")].count(i) == 1 for i in real_ids)
    assert len(mix.clips("test")) == len(plain.clips("test")) + len(HumanML3DReader(real).clips("test"))


def test_clashing_ids_and_bad_weights_are_refused(two_corpora, tmp_path):
    a, _ = two_corpora
    copy = tmp_path / "copy"
    shutil.copytree(a, copy)
    with pytest.raises(DataError, match="ids must be unique"):
        write_mix([Source(a), Source(copy)], tmp_path / "mix")
    with pytest.raises(ValueError, match="positive number"):
        parse_source("data/corpus:0")
    assert parse_source("data/corpus:2") == Source(parse_source("data/corpus").path, 2.0)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="refusing to replace"):
        write_mix([Source(a)], tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
