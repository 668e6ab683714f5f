"""The Bandai Namco converter: takes the test writes itself (corpus motions as Bandai-named BVH), and
the shared archive when it is present."""

from __future__ import annotations

import json
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest

from backend.motion.bvh import write_bvh
from backend.motion.bvh_read import resample
from training.corpus.actions import Action, Sequence, synthesize
from training.data.bandai_namco import SETS, SourceError, convert, find_takes
from training.data.humanml3d import HumanML3DReader
from training.data.real_captions import styles_in_caption

ARCHIVE = (
    Path(__file__).resolve().parents[2]
    / ".."
    / "shared"
    / "data"
    / "bandai_namco"
    / "Bandai-Namco-Research-Motiondataset.tar.xz"
)

# t2m joint names -> the Bandai Namco skeleton's (Spine2 has no counterpart there: renamed out of the map)
BANDAI_NAMES = {
    "Pelvis": "Hips",
    "L_Hip": "UpperLeg_L",
    "R_Hip": "UpperLeg_R",
    "Spine1": "Spine",
    "L_Knee": "LowerLeg_L",
    "R_Knee": "LowerLeg_R",
    "Spine2": "SpineMid",
    "L_Ankle": "Foot_L",
    "R_Ankle": "Foot_R",
    "Spine3": "Chest",
    "L_Foot": "Toes_L",
    "R_Foot": "Toes_R",
    "Neck": "Neck",
    "L_Collar": "Shoulder_L",
    "R_Collar": "Shoulder_R",
    "Head": "Head",
    "L_Shoulder": "UpperArm_L",
    "R_Shoulder": "UpperArm_R",
    "L_Elbow": "LowerArm_L",
    "R_Elbow": "LowerArm_R",
    "L_Wrist": "Hand_L",
    "R_Wrist": "Hand_R",
}

TAKES = {  # file label -> the corpus action that shows it
    "walk": ("walk", {"direction": "forward", "steps": 8, "speed": "normal"}),
    "run": ("run", {"direction": "forward", "steps": 10, "speed": "normal"}),
    "wave-left-hand": ("wave", {"side": "left", "count": 3}),
    "wave-right-hand": ("wave", {"side": "right", "count": 3}),
    "raise-up-both-hands": ("raise_arms", {"side": "both", "hold": 1.0}),
}


def write_take(
    folder: Path, set_number: int, label: str, style: str, number: int, family: str, params: dict, seed: int
) -> Path:
    motion = synthesize(Sequence((Action(family, params),)), np.random.default_rng(seed), "t2m")
    joints = resample(np.asarray(motion.joints) * 100.0, 20.0, 30.0)  # Bandai Namco: cm, 30 fps
    path = folder / f"dataset-{set_number}_{label}_{style}_{number:03d}.bvh"
    write_bvh(path, joints, fps=30.0, scale=1.0, position_channels="root")
    text = path.read_text()
    for ours, theirs in BANDAI_NAMES.items():
        text = re.sub(rf"\b(ROOT|JOINT) {ours}\b", rf"\1 {theirs}", text)
    path.write_text(text)
    path.with_suffix(".json").write_text(json.dumps({"content": 0, "style": 0}))
    return path


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bandai") / "Bandai-Namco-Research-Motiondataset"
    for name in SETS:
        (root / "dataset" / name / "data").mkdir(parents=True)
        (root / "dataset" / name / "LICENSE").write_text("CC BY-NC 4.0\n")
    data2 = root / "dataset" / SETS[1] / "data"
    seed = 0
    for label, (family, params) in TAKES.items():
        for style in ("normal", "elderly"):
            for number in range(1, 4):
                write_take(data2, 2, label, style, number, family, params, seed)
                seed += 1
    write_take(root / "dataset" / SETS[0] / "data", 1, "bye", "happy", 1, "wave", {"side": "right", "count": 2}, 99)
    return root


@pytest.fixture(scope="module")
def converted(source, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("out") / "bandai-namco"
    return out, convert(source, out, workers=1)


def test_every_take_is_converted_with_mirrors_splits_and_licence(converted):
    out, manifest = converted
    assert manifest["takes"] == 31 and not manifest["left_out"]
    reader = HumanML3DReader(out)
    ids = reader.split_ids("all")
    assert len(ids) == 62 and sum(i.startswith("M") for i in ids) == 31
    splits = {s: set((out / f"{s}.txt").read_text().split()) for s in ("train", "val", "test")}
    assert splits["train"] and splits["test"]
    assert set().union(*splits.values()) == set(ids) and sum(map(len, splits.values())) == len(ids)
    for clip_id in ids:  # a take and its mirror share a split
        partner = clip_id[1:] if clip_id.startswith("M") else "M" + clip_id
        assert [s for s in splits if clip_id in splits[s]] == [s for s in splits if partner in splits[s]]
    assert (out / f"LICENSE-{SETS[1]}").read_text() == "CC BY-NC 4.0\n"
    assert "CC BY-NC 4.0" in (out / "README.md").read_text()
    clips = reader.clips("all")
    assert all(reader.features(c).shape[1] == 263 for c in clips)


def test_captions_say_the_measured_side_and_one_style_at_most(converted):
    out, manifest = converted
    for record in manifest["records"]:
        label = record["label"]
        texts = (out / "texts" / f"{record['take']}.txt").read_text().splitlines()
        mirror = (out / "texts" / f"M{record['take']}.txt").read_text().splitlines()
        assert len(texts) >= 3
        captions = [t.split("#")[0] for t in texts]
        mirrored = [t.split("#")[0] for t in mirror]
        if label == "wave-left-hand":
            assert record["measured"]["side"] == "left"
            assert all("left hand" in c for c in captions) and all("right hand" in c for c in mirrored)
        if label in ("wave-right-hand", "bye"):
            assert record["measured"]["side"] == "right"
            assert all("right hand" in c for c in captions)
        if label in ("walk", "run"):
            assert record["measured"]["forward_m"] > 1.0
        for caption in captions:
            styles = styles_in_caption(caption)
            assert len(styles) <= 1
            expected = {"normal": [], "elderly": ["elderly"], "happy": ["happy"]}[record["style"]]
            assert styles == expected, caption


def test_conversion_is_deterministic(source, converted, tmp_path):
    out, _ = converted
    again = tmp_path / "again"
    convert(source, again, workers=2)
    for sub in ("texts", "new_joint_vecs"):
        for path in sorted((out / sub).iterdir()):
            assert (again / sub / path.name).read_bytes() == path.read_bytes()
    assert (again / "train.txt").read_text() == (out / "train.txt").read_text()


def test_a_take_against_its_label_is_refused(source, tmp_path):
    bad = tmp_path / "bad"
    for name in SETS:
        (bad / "dataset" / name / "data").mkdir(parents=True)
    write_take(
        bad / "dataset" / SETS[1] / "data", 2, "wave-right-hand", "normal", 1, "wave", {"side": "left", "count": 3}, 5
    )
    with pytest.raises(SourceError, match="wave-right-hand_normal_001: labelled right hand, measured left"):
        convert(bad, tmp_path / "out", workers=1)
    assert not (tmp_path / "out").exists()


def test_other_folders_are_refused_clearly(source, tmp_path):
    with pytest.raises(SourceError, match="not the Bandai Namco Research Motion Dataset"):
        find_takes(tmp_path)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="refusing to replace"):
        convert(source, tmp_path / "out", workers=1)
    assert (tmp_path / "out" / "mine.txt").read_text() == "keep me"


@pytest.mark.skipif(not ARCHIVE.is_file(), reason="../shared/data/bandai_namco is absent")
def test_the_shared_archive_sides_and_directions(tmp_path):
    """Every 20th take of the published archive: all checks pass, hands and directions as measured."""
    with tarfile.open(ARCHIVE, "r:xz") as archive:
        members = [m for m in archive.getmembers() if m.isfile()]
        takes = sorted(m.name for m in members if m.name.endswith(".bvh"))[::20]
        wanted = set(takes) | {m.name for m in members if m.name.endswith("LICENSE")}
        archive.extractall(tmp_path, members=[m for m in members if m.name in wanted], filter="data")
    source = tmp_path / "Bandai-Namco-Research-Motiondataset"
    manifest = convert(source, tmp_path / "out", workers=2)
    assert manifest["takes"] == len(takes) >= 140
    checked = [r for r in manifest["records"] if "measured" in r]
    for record in checked:
        label, measured = record["label"], record["measured"]
        if label.endswith("left-hand"):
            assert measured["left_wrist_rise"] > 2 * measured["right_wrist_rise"]
        if label.endswith("right-hand"):
            assert measured["right_wrist_rise"] > 2 * measured["left_wrist_rise"]
        if label in ("walk", "run", "dash"):
            assert measured["forward_m"] > 0.5
        if label == "walk-back":
            assert measured["forward_m"] < -0.5
    assert (tmp_path / "out" / f"LICENSE-{SETS[1]}").is_file()
