"""The corpus writer: HumanML3D layout, consistent lengths, splits, held-out set, determinism."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from backend.motion.features import FeatureLayout, joints_from_features
from training.cli.main import main as training_main
from training.corpus.actions import Sequence
from training.corpus.captions import mirror_caption, mirror_sequence
from training.corpus.writer import CorpusConfig, possible_orders, write_corpus

SPLITS = ("train", "val", "test")


def read_ids(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line]


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("corpus") / "c40"
    write_corpus(out, CorpusConfig(motions=40, seed=0, workers=2))
    return out


def test_layout_is_complete(corpus):
    for name in (
        "Mean.npy",
        "Std.npy",
        "train.txt",
        "val.txt",
        "test.txt",
        "all.txt",
        "heldout.json",
        "heldout.txt",
        "corpus.json",
    ):
        assert (corpus / name).is_file(), name
    assert not corpus.with_name(corpus.name + ".partial").exists()
    ids = read_ids(corpus / "all.txt")
    assert len(ids) == 80 and len(set(ids)) == 80
    assert ids[:2] == ["000000", "M000000"]
    for clip_id in ids:
        for sub, ext in (("new_joint_vecs", "npy"), ("new_joints", "npy"), ("texts", "txt"), ("keys", "json")):
            assert (corpus / sub / f"{clip_id}.{ext}").is_file(), (sub, clip_id)
    manifest = json.loads((corpus / "corpus.json").read_text())
    assert manifest["base_motions"] == 40 and manifest["clips"] == 80 and manifest["skeleton"] == "t2m"
    assert sum(manifest["splits"].values()) == 80
    assert list(corpus.rglob("*.tmp")) == []


def test_lengths_are_consistent(corpus):
    for clip_id in read_ids(corpus / "all.txt"):
        features = np.load(corpus / "new_joint_vecs" / f"{clip_id}.npy")
        joints = np.load(corpus / "new_joints" / f"{clip_id}.npy")
        key = json.loads((corpus / "keys" / f"{clip_id}.json").read_text())
        assert features.dtype == np.float32 and joints.dtype == np.float32
        assert features.shape == (key["joint_frames"] - 1, 263)
        assert joints.shape == (features.shape[0], 22, 3)
        assert 2.0 <= key["joint_frames"] / 20.0 <= 9.8
        # new_joints holds the joints recovered from the features, as in HumanML3D
        np.testing.assert_allclose(joints, joints_from_features(features.astype(np.float64)), atol=1e-4)


def test_texts_follow_the_humanml3d_format_and_mirror(corpus):
    for clip_id in read_ids(corpus / "all.txt"):
        lines = (corpus / "texts" / f"{clip_id}.txt").read_text().splitlines()
        assert len(lines) >= 3 and len(set(lines)) == len(lines)
        for line in lines:
            caption, tokens, start, end = line.split("#")
            assert caption and (start, end) == ("0.0", "0.0")
            for token in tokens.split(" "):
                word, tag = token.split("/")
                assert word == word.lower() and tag in {
                    "DET",
                    "PRON",
                    "ADP",
                    "ADV",
                    "CCONJ",
                    "SCONJ",
                    "ADJ",
                    "NUM",
                    "AUX",
                    "INTJ",
                    "VERB",
                    "NOUN",
                }, token
        if not clip_id.startswith("M"):
            mirrored = (corpus / "texts" / f"M{clip_id}.txt").read_text().splitlines()
            assert [m.split("#")[0] for m in mirrored] == [mirror_caption(line.split("#")[0]) for line in lines]


def test_keys_record_the_generator_and_the_mirror(corpus):
    for clip_id in read_ids(corpus / "all.txt")[::2]:
        key = json.loads((corpus / "keys" / f"{clip_id}.json").read_text())
        mkey = json.loads((corpus / "keys" / f"M{clip_id}.json").read_text())
        assert key["seed"] == 0 and key["mirrored"] is False and mkey["mirrored"] is True
        assert Sequence.from_key(mkey["actions"]) == mirror_sequence(Sequence.from_key(key["actions"]))
        assert mkey["contacts"] == {"left": key["contacts"]["right"], "right": key["contacts"]["left"]}
        assert len(key["segments"]) == len(key["actions"])
        assert key["captions"] == [
            line.split("#")[0] for line in (corpus / "texts" / f"{clip_id}.txt").read_text().splitlines()
        ]


def test_mean_std_come_from_the_train_split(corpus):
    mean, std = np.load(corpus / "Mean.npy"), np.load(corpus / "Std.npy")
    assert mean.shape == (263,) and std.shape == (263,) and np.all(std > 0)
    train = np.concatenate(
        [np.load(corpus / "new_joint_vecs" / f"{i}.npy").astype(np.float64) for i in read_ids(corpus / "train.txt")]
    )
    np.testing.assert_allclose(mean, train.mean(axis=0), rtol=1e-4, atol=1e-5)
    layout = FeatureLayout(22)
    # HumanML3D's grouped std: one value per block, the mean of that block's per-dim stds
    per_dim = train.std(axis=0)
    for block in (layout.positions, layout.rotations, layout.velocities, layout.foot_contacts):
        np.testing.assert_allclose(std[block], per_dim[block].mean(), rtol=1e-4)


def test_splits_are_disjoint_by_motion_and_mirror_consistent(corpus):
    splits = {name: read_ids(corpus / f"{name}.txt") for name in SPLITS}
    seen = [i for ids in splits.values() for i in ids]
    assert sorted(seen) == sorted(read_ids(corpus / "all.txt"))
    for name, ids in splits.items():
        bases = {i.lstrip("M") for i in ids}
        assert set(ids) == bases | {"M" + b for b in bases}, name
    assert splits["train"] and splits["test"]


def test_held_out_orders_and_values_never_reach_train(corpus):
    held = json.loads((corpus / "heldout.json").read_text())
    orders = {tuple(o) for o in held["orders"]}
    for length in (2, 3):
        possible = possible_orders(length)
        listed = [o for o in orders if len(o) == length]
        assert len(listed) >= 0.1 * len(possible) and set(listed) <= set(possible)
    values = [(v["family"], v["param"], v["value"]) for v in held["values"]]
    families = {f for f, _, _ in values}
    assert "jump" in families and "clap" in families and {"walk", "jog", "run"} <= families
    test_ids = set(read_ids(corpus / "test.txt"))
    assert set(held["ids"]) <= test_ids and read_ids(corpus / "heldout.txt") == held["ids"]
    for clip_id in read_ids(corpus / "train.txt") + read_ids(corpus / "val.txt"):
        key = json.loads((corpus / "keys" / f"{clip_id}.json").read_text())
        seq = Sequence.from_key(key["actions"])
        assert not (len(seq.actions) > 1 and seq.families in orders), clip_id
        for action in seq.actions:
            for family, name, value in values:
                assert not (action.family == family and action.get(name) == value), clip_id
    assert held["ids"], "a 40-motion corpus with these shares holds some held-out motion"


def test_same_seed_same_bytes_whatever_the_workers(corpus, tmp_path):
    again = tmp_path / "again"
    write_corpus(again, CorpusConfig(motions=40, seed=0, workers=1))
    assert tree_digest(again) == tree_digest(corpus)
    other = tmp_path / "other"
    write_corpus(other, CorpusConfig(motions=5, seed=1, workers=1))
    assert tree_digest(other)["new_joint_vecs/000000.npy"] != tree_digest(corpus)["new_joint_vecs/000000.npy"]


def test_kit_variant_writes_251_dim_features(tmp_path):
    out = tmp_path / "kit"
    manifest = write_corpus(out, CorpusConfig(motions=6, seed=0, skeleton="kit", workers=1))
    assert manifest["feature_dim"] == 251 and manifest["fps"] == 12.5
    for clip_id in read_ids(out / "all.txt"):
        features = np.load(out / "new_joint_vecs" / f"{clip_id}.npy")
        assert features.shape[1] == 251
        assert np.load(out / "new_joints" / f"{clip_id}.npy").shape == (features.shape[0], 21, 3)
    assert np.load(out / "Mean.npy").shape == (251,)


def test_cli_writes_refuses_to_overwrite_and_previews(tmp_path, capsys):
    out = tmp_path / "cli"
    assert training_main(["corpus", "--out", str(out), "--motions", "3", "--seed", "2", "--workers", "1"]) == 0
    assert (out / "corpus.json").is_file()
    assert training_main(["corpus", "--out", str(out), "--motions", "3"]) == 2
    assert "exists" in capsys.readouterr().err
    assert training_main(["corpus", "--out", str(out), "--motions", "2", "--workers", "1", "--overwrite"]) == 0
    assert json.loads((out / "corpus.json").read_text())["base_motions"] == 2
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("keep me")
    assert training_main(["corpus", "--out", str(stranger), "--motions", "2", "--overwrite"]) == 2
    assert (stranger / "notes.txt").read_text() == "keep me"
    assert training_main(["corpus", "--out", str(tmp_path / "x"), "--motions", "0"]) == 2
    png = tmp_path / "strip.png"
    capsys.readouterr()
    assert training_main(["preview", str(out / "M000001"), "--out", str(png), "--frames", "5"]) == 0
    assert capsys.readouterr().out.strip() == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert training_main(["preview", str(out / "999999")]) == 2


def test_preview_of_a_joints_file_writes_the_given_lines(tmp_path, capsys):
    from training.corpus import preview as preview_module

    out = tmp_path / "cli"
    assert training_main(["corpus", "--out", str(out), "--motions", "1", "--seed", "3", "--workers", "1"]) == 0
    joints = np.load(out / "new_joints" / "000000.npy")
    samples = np.stack([joints, joints])  # (M, T, J, 3): the first sample is drawn
    np.save(tmp_path / "generated.npy", samples.astype(np.float32))
    seen = {}
    real_render = preview_module.render_film_strip

    def spy(joints, captions, out, **kwargs):
        seen.update(joints=joints, captions=captions, title=kwargs.get("title"))
        return real_render(joints, captions, out, **kwargs)

    preview_module.render_film_strip = spy
    try:
        assert (
            training_main(
                [
                    "preview",
                    str(tmp_path / "generated.npy"),
                    "--text",
                    "prompt: a person jumps",
                    "--text",
                    "caption: someone jumps",
                ]
            )
            == 0
        )
    finally:
        preview_module.render_film_strip = real_render
    assert (tmp_path / "generated.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert seen["captions"] == ["prompt: a person jumps", "caption: someone jumps"]
    assert seen["joints"].shape == joints.shape
    np.save(tmp_path / "bad.npy", np.zeros((10, 7, 3)))
    capsys.readouterr()
    assert training_main(["preview", str(tmp_path / "bad.npy")]) == 2
    assert "expected joints" in capsys.readouterr().err
