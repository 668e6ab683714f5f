"""The HumanML3D-layout reader: splits, caption crops, MoMask's skips, and every malformed input."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from training.data import Caption, DataError, HumanML3DReader, parse_caption_line, read_captions

WHOLE = "a person walks forward.#a/DET person/NOUN walk/VERB forward/ADV#0.0#0.0"


def timed(start: str, end: str, text: str = "a person waves") -> str:
    return f"{text}#a/DET person/NOUN wave/VERB#{start}#{end}"


def write_folder(
    root: Path,
    clips: dict[str, tuple[int, list[str]]],
    splits: dict[str, list[str]],
    dim: int = 263,
    joints: int = 22,
    seed: int = 0,
    stats: bool = True,
) -> Path:
    """A HumanML3D-layout folder: clips maps id -> (feature frames, caption lines)."""
    rng = np.random.default_rng(seed)
    for sub in ("new_joint_vecs", "new_joints", "texts"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for clip_id, (frames, lines) in clips.items():
        np.save(root / "new_joint_vecs" / f"{clip_id}.npy", rng.normal(size=(frames, dim)).astype(np.float32))
        np.save(root / "new_joints" / f"{clip_id}.npy", rng.normal(size=(frames, joints, 3)).astype(np.float32))
        (root / "texts" / f"{clip_id}.txt").write_text("".join(line + "\n" for line in lines))
    for name, ids in splits.items():
        (root / f"{name}.txt").write_text("".join(i + "\n" for i in ids))
    if stats:
        np.save(root / "Mean.npy", rng.normal(size=dim).astype(np.float32))
        np.save(root / "Std.npy", rng.uniform(0.5, 2.0, size=dim).astype(np.float32))
    return root


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    clips = {
        "000001": (120, [WHOLE, timed("1.0", "4.0"), timed("0.0", "1.0")]),  # sub-clip of 20 frames: too short
        "000002": (60, [timed("0.5", "3.0")]),  # only a timed caption: no whole clip
        "000003": (39, [WHOLE]),  # shorter than t2m's 40 frames
        "000004": (200, [WHOLE]),  # MoMask keeps < 200 frames
        "000005": (199, [WHOLE, timed("0.0", "9.95")]),  # 199-frame crop kept
        "M000001": (120, [WHOLE]),
    }
    return write_folder(
        tmp_path / "data",
        clips,
        {"train": list(clips), "test": ["000001", "000002"], "train_val": ["000005", "000001"]},
    )


def test_detects_skeleton_and_lists_splits(folder: Path):
    reader = HumanML3DReader(folder)
    assert reader.skeleton.name == "t2m" and reader.feature_dim == 263 and reader.fps == 20
    assert reader.available_splits() == ["test", "train", "train_val"]
    assert reader.split_ids("train_val") == ["000005", "000001"]


def test_clips_follow_momask_crops_and_skips(folder: Path, caplog):
    reader = HumanML3DReader(folder)
    with caplog.at_level(logging.WARNING, logger="training.data.humanml3d"):
        clips = reader.clips("train")
    by_id = {clip.id: clip for clip in clips}
    assert sorted(by_id) == ["000001", "000001:2", "000002:1", "000005", "000005:2", "M000001"]
    # the timed caption on line 2 becomes its own sub-clip of frames [20, 80)
    sub = by_id["000001:2"]
    assert (sub.source_id, sub.start, sub.end, sub.length, sub.is_subclip) == ("000001", 20, 80, 60, True)
    assert [c.text for c in sub.captions] == ["a person waves"]
    # the whole clip keeps only the untimed caption
    assert [c.line for c in by_id["000001"].captions] == [1] and not by_id["000001"].is_subclip
    assert (by_id["000002:1"].start, by_id["000002:1"].end) == (10, 60)
    assert by_id["000005:2"].length == 199
    assert clips.skipped == {"clip_too_short": 1, "clip_too_long": 1, "subclip_too_short": 1}
    assert reader.skipped == clips.skipped
    summaries = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(summaries) == 1
    assert "1 clips shorter than min_frames" in summaries[0].getMessage()
    # the features of a sub-clip are the crop of its source file
    source = np.load(folder / "new_joint_vecs" / "000001.npy")
    np.testing.assert_array_equal(reader.features(sub), source[20:80])
    assert reader.features(sub).dtype == np.float32
    np.testing.assert_array_equal(reader.joints(sub), np.load(folder / "new_joints" / "000001.npy")[20:80])


def test_skip_counts_accumulate_and_limits_can_be_lifted(folder: Path):
    reader = HumanML3DReader(folder)
    reader.clips("train")
    everything = reader.clips("train", min_frames=0, max_frames=None)
    assert "000003" in [c.id for c in everything] and "000004" in [c.id for c in everything]
    assert everything.skipped == {}
    assert reader.skipped["clip_too_short"] == 1  # the first call's counts remain
    assert "clips longer than max_frames" in reader.report()


def test_without_captions_reads_no_texts(folder: Path):
    (folder / "texts" / "000002.txt").unlink()
    clips = HumanML3DReader(folder).clips("train", captions=False, max_frames=None)
    assert [c.id for c in clips] == ["000001", "000002", "000004", "000005", "M000001"]
    assert all(c.start == 0 and c.captions == () for c in clips)


def test_nan_times_are_read_as_zero_like_humanml3d(tmp_path: Path):
    lines = [timed("0.0", "nan", "whole"), timed("nan", "2.5", "first part"), timed("2.0", "nan", "dropped")]
    root = write_folder(tmp_path, {"a": (100, lines)}, {"train": ["a"]})
    clips = HumanML3DReader(root).clips("train")
    by_id = {c.id: c for c in clips}
    assert [c.text for c in by_id["a"].captions] == ["whole"]
    assert (by_id["a:2"].start, by_id["a:2"].end) == (0, 50)
    assert clips.skipped == {"caption_nan_time": 1}


def test_crop_one_frame_past_the_clip_is_cut_and_counted(tmp_path: Path):
    # features are one frame shorter than the joints: a caption ending with the clip lands one frame past it
    root = write_folder(tmp_path, {"a": (99, [timed("1.0", "5.0")])}, {"train": ["a"]})
    clips = HumanML3DReader(root).clips("train")
    assert (clips[0].start, clips[0].end) == (20, 99) and clips.clamped_crops == 1
    assert "cut at its end" in clips.report()


@pytest.mark.parametrize("start,end", [("1.0", "5.2"), ("5.0", "6.0")])
def test_crop_outside_the_clip_names_file_and_line(tmp_path: Path, start: str, end: str):
    root = write_folder(tmp_path, {"a": (99, [WHOLE, timed(start, end)])}, {"train": ["a"]})
    with pytest.raises(DataError, match="outside the clip") as info:
        HumanML3DReader(root).clips("train")
    assert info.value.file == root / "texts" / "a.txt" and info.value.line == 2
    assert f"{root / 'texts' / 'a.txt'}:2:" in str(info.value)


def test_kit_is_detected_and_crops_at_its_frame_rate(tmp_path: Path):
    lines = [WHOLE, timed("0.0", "2.0")]
    root = write_folder(tmp_path, {"k1": (30, lines), "k2": (23, [WHOLE])}, {"test": ["k1", "k2"]}, dim=251, joints=21)
    reader = HumanML3DReader(root)
    assert reader.skeleton.name == "kit" and reader.fps == 12.5
    clips = reader.clips("test")
    assert [(c.id, c.start, c.end) for c in clips] == [("k1:2", 0, 25), ("k1", 0, 30)]
    assert clips.skipped == {"clip_too_short": 1}  # KIT's minimum is 24 frames
    assert reader.joints(clips[0]).shape == (25, 21, 3)


def test_duplicate_split_ids_are_counted(tmp_path: Path):
    root = write_folder(tmp_path, {"a": (50, [WHOLE])}, {"train": ["a", "a", ""]})
    clips = HumanML3DReader(root).clips("train")
    assert len(clips) == 1 and clips.skipped == {"duplicate_split_id": 1}


def test_cache_keeps_one_read_only_copy(folder: Path):
    reader = HumanML3DReader(folder, cache=True)
    clip = reader.clips("test")[0]
    first = reader.features(clip)
    assert np.shares_memory(first, reader.features(clip)) and not first.flags.writeable
    uncached = HumanML3DReader(folder)
    assert not np.shares_memory(uncached.features(clip), uncached.features(clip))


def test_mean_std_are_checked(folder: Path):
    mean, std = HumanML3DReader(folder).mean_std()
    assert mean.shape == std.shape == (263,) and (std > 0).all()


# ---------------------------------------------------------------------- malformed input


def expect_error(match: str, file: Path, line: int | None = None):
    class Check:
        def __enter__(self):
            self.raises = pytest.raises(DataError, match=match)
            self.info = self.raises.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.raises.__exit__(*exc)
            error = self.info.value
            assert error.file == file, f"error names {error.file}, expected {file}"
            assert error.line == line
            assert str(file) in str(error)
            return handled

    return Check()


def test_missing_split_file(folder: Path):
    with expect_error("split file is missing.*test, train, train_val", folder / "val.txt"):
        HumanML3DReader(folder).clips("val")


def test_split_id_without_features_names_split_line(folder: Path):
    (folder / "test.txt").write_text("000001\n000099\n")
    with expect_error("'000099' is listed but its features", folder / "test.txt", 2):
        HumanML3DReader(folder).clips("test")


def test_split_line_that_is_not_an_id(folder: Path):
    (folder / "test.txt").write_text("000001\n../000002\n")
    with expect_error("is not a clip id", folder / "test.txt", 2):
        HumanML3DReader(folder).split_ids("test")


def test_wrong_feature_dim_names_file(folder: Path):
    np.save(folder / "new_joint_vecs" / "000002.npy", np.zeros((60, 251), np.float32))
    with expect_error(r"shape \(60, 251\), expected \(T, 263\)", folder / "new_joint_vecs" / "000002.npy"):
        HumanML3DReader(folder).clips("test")


def test_dim_matching_no_skeleton_names_file(tmp_path: Path):
    root = write_folder(tmp_path, {"a": (50, [WHOLE])}, {"train": ["a"]}, dim=100)
    with expect_error("match no skeleton.*263 \\(t2m\\)", root / "new_joint_vecs" / "a.npy"):
        HumanML3DReader(root)


def test_missing_feature_folder(tmp_path: Path):
    with expect_error("new_joint_vecs/ is missing", tmp_path / "new_joint_vecs"):
        HumanML3DReader(tmp_path)


def test_corrupt_npy_names_file(folder: Path):
    (folder / "new_joint_vecs" / "000002.npy").write_bytes(b"not numpy")
    with expect_error("not a readable .npy", folder / "new_joint_vecs" / "000002.npy"):
        HumanML3DReader(folder).clips("test")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_features_name_file(folder: Path, bad: float):
    path = folder / "new_joint_vecs" / "000001.npy"
    features = np.load(path)
    features[7, 100] = bad
    np.save(path, features)
    reader = HumanML3DReader(folder)
    clip = reader.clips("test")[0]
    with expect_error(r"1 NaN/inf values in features, the first at index \(7, 100\)", path):
        reader.features(clip)


def test_joints_of_wrong_length_name_file(folder: Path):
    path = folder / "new_joints" / "000001.npy"
    np.save(path, np.zeros((121, 22, 3), np.float32))
    reader = HumanML3DReader(folder)
    with expect_error(r"joints have shape \(121, 22, 3\), expected \(120, 22, 3\)", path):
        reader.joints(reader.clips("test")[0])


def test_missing_text_file(folder: Path):
    path = folder / "texts" / "000002.txt"
    path.unlink()
    with expect_error("caption file is missing", path):
        HumanML3DReader(folder).clips("test")


@pytest.mark.parametrize(
    "line,match",
    [
        ("", "empty caption line"),
        ("   ", "empty caption line"),
        ("a person walks#a/DET person/NOUN#0.0", "4 fields"),
        ("a person walks#a/DET#0.0#0.0#0.0", "4 fields"),
        ("#a/DET person/NOUN#0.0#0.0", "empty caption text"),
        ("a person walks##0.0#0.0", "no tokens"),
        ("a person walks#a/DET person#0.0#0.0", "'person' is not of the form word/POS"),
        ("a person walks#a/DET#zero#1.0", "start time 'zero' is not a number"),
        ("a person walks#a/DET#1.0#inf", "finite number"),
        ("a person walks#a/DET#-1.0#2.0", "finite number"),
        ("a person walks#a/DET#3.0#2.0", "start 3.0 s is not before end 2.0 s"),
        ("a person walks#a/DET#2.0#2.0", "not before end"),
    ],
)
def test_malformed_caption_line_names_file_and_line(folder: Path, line: str, match: str):
    path = folder / "texts" / "000001.txt"
    path.write_text(f"{WHOLE}\n{line}\n{WHOLE}\n")
    with expect_error(match, path, 2):
        HumanML3DReader(folder).clips("test")


def test_caption_file_without_captions(folder: Path):
    path = folder / "texts" / "000001.txt"
    path.write_text("\n\n")
    with expect_error("no captions", path):
        HumanML3DReader(folder).clips("test")


def test_trailing_blank_lines_are_allowed(tmp_path: Path):
    path = tmp_path / "x.txt"
    path.write_text(WHOLE + "\n\n\n")
    assert [c.line for c in read_captions(path)] == [1]


def test_mean_of_wrong_shape(folder: Path):
    np.save(folder / "Mean.npy", np.zeros(251, np.float32))
    with expect_error(r"Mean has shape \(251,\), expected \(263,\)", folder / "Mean.npy"):
        HumanML3DReader(folder).mean_std()


def test_zero_std(folder: Path):
    std = np.ones(263, np.float32)
    std[42] = 0.0
    np.save(folder / "Std.npy", std)
    with expect_error("Std is <= 0 in 1 dims \\(the first is dim 42\\)", folder / "Std.npy"):
        HumanML3DReader(folder).mean_std()


def test_missing_statistics_and_other_paths(folder: Path, tmp_path: Path):
    (folder / "Std.npy").unlink()
    with expect_error("file is missing", folder / "Std.npy"):
        HumanML3DReader(folder).mean_std()
    np.save(tmp_path / "std.npy", np.full(263, 2.0, np.float32))
    _, std = HumanML3DReader(folder, std_path=tmp_path / "std.npy").mean_std()
    assert (std == 2.0).all()


def test_nonexistent_root(tmp_path: Path):
    with expect_error("does not exist", tmp_path / "nope"):
        HumanML3DReader(tmp_path / "nope")


def test_caption_parsing_fields():
    caption = parse_caption_line("a man jumps.#a/DET man/NOUN jump/VERB#1.25#3.5", "t.txt", 4)
    assert caption == Caption("a man jumps.", ("a/DET", "man/NOUN", "jump/VERB"), 1.25, 3.5, 4)
    assert caption.words == ("a", "man", "jump") and caption.pos_tags == ("DET", "NOUN", "VERB")
    assert caption.frame_range(20) == (25, 70) and not caption.whole_clip
    assert parse_caption_line("x#and/or/CCONJ#0.0#0.0", "t.txt", 1).words == ("and/or",)
