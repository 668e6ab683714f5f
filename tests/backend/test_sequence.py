"""Sequences of prompts made into one continuous motion."""

from __future__ import annotations

import numpy as np
import pytest

from backend.sequence import (
    BLEND_FRAMES,
    MAX_SEGMENTS,
    Segment,
    SequenceCancelled,
    SequenceError,
    blend_seam,
    generate_sequence,
    read_sequence_file,
    validate_segments,
)


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    from backend.service.engine import Engine
    from tests.backend.bundle_helpers import make_tiny_full_bundle

    return Engine(make_tiny_full_bundle(tmp_path_factory.mktemp("seq")), device="cpu", batching=False)


def test_segments_are_checked_with_the_segment_named():
    assert validate_segments([("walks", 2), Segment(" waves ", 1.5)]) == [Segment("walks", 2.0), Segment("waves", 1.5)]
    for segments, message in (
        ([], "at least one segment"),
        ([("walks", 2)] * (MAX_SEGMENTS + 1), "more than the 64"),
        ([("walks", 2), ("", 2)], "segment 1: the text is empty"),
        ([("walks", True)], "segment 0: seconds must be a number"),
        ([("walks", 0.2)], "segment 0: 0.2 s is shorter"),
        ([("walks", 9.0)] * 34, "more than the 300 s"),
    ):
        with pytest.raises(SequenceError, match=message):
            validate_segments(segments)


def test_a_seam_continues_position_and_velocity():
    previous = np.cumsum(np.full((10, 22, 3), 0.05), axis=0)  # constant velocity 0.05 per frame and axis
    # the model's version of previous' last two frames and what follows: 30 cm off, slower (0.02)
    overlapping = previous[-2] + 0.3 + np.arange(32)[:, None, None] * np.full((1, 22, 3), 0.02)
    from backend.motion.skeleton import T2M

    blended = blend_seam(previous, overlapping, T2M.parents)
    assert blended.shape == (30, 22, 3)
    joined = np.concatenate([previous, blended])
    velocity = np.diff(joined, axis=0)[:, 0, 0]
    # the first new frame goes on at the previous velocity (to 0.2 mm: the quintic's first discrete step),
    # and the velocity then turns smoothly into the new motion's: the 30 cm and the 0.03 per frame
    # spread over the blend, never more than 3 mm per frame of velocity change
    assert abs(blended[0, 0, 0] - (previous[-1, 0, 0] + 0.05)) < 2e-4
    assert np.abs(np.diff(velocity)).max() < 0.003
    np.testing.assert_allclose(blended[BLEND_FRAMES - 1 :], overlapping[BLEND_FRAMES + 1 :])  # the correction ends
    # with no jump where it ends: the velocity settles, its changes shrinking to nothing
    settling = np.abs(np.diff(velocity[-13:-9]))
    assert (np.diff(settling) < 0).all() and settling[-1] < 1e-4, settling
    # pasted straight after previous, the new frames would jump by the 30 cm miss and lose the velocity
    raw = np.diff(np.concatenate([previous, overlapping[2:]]), axis=0)[:, 0, 0]
    assert np.abs(np.diff(raw)).max() > 0.25


def test_a_seam_turns_the_bones_without_stretching_them():
    from backend.motion.features import bone_lengths
    from backend.motion.skeleton import T2M
    from backend.motion.synthetic import random_motion

    previous = random_motion("t2m", 40, seed=1).astype(np.float64)
    # the model's version: another pose (every bone pointing elsewhere), 20 cm off, of its own bone lengths
    other = random_motion("t2m", 42, seed=2).astype(np.float64)
    overlapping = other - other[0, 0] + previous[-2, 0] + 0.2
    blended = blend_seam(previous, overlapping, T2M.parents)
    np.testing.assert_allclose(bone_lengths(blended), bone_lengths(overlapping[2:]), atol=1e-9)  # rigid throughout
    np.testing.assert_allclose(blended[BLEND_FRAMES - 1 :], overlapping[BLEND_FRAMES + 1 :], atol=1e-9)
    # continuous: the first new frame is where previous goes on at its velocity, to within its own change of
    # velocity per frame (the bones turn on, the joints do not go straight on), though the model's pose is far
    expected = 2 * previous[-1] - previous[-2]
    own = np.linalg.norm(previous[-1] - 2 * previous[-2] + previous[-3], axis=-1)
    miss = np.linalg.norm(blended[0] - expected, axis=-1)
    assert (miss <= 2 * own + 1e-3).all(), (miss, own)
    assert np.linalg.norm(overlapping[2] - expected, axis=-1).max() > 10 * miss.max()
    with pytest.raises(ValueError, match="parents must come before"):
        blend_seam(previous, overlapping, (1, -1) + tuple(T2M.parents[2:]))


def test_clip_lengths_give_the_frames_asked_for_in_whole_tokens():
    from backend.sequence import _pieces, segment_frames

    for frames in (7, 8, 150, 187, 188, 189, 372, 1000):
        sizes = _pieces(frames, 188, 4, overlap=1)
        assert all(size % 4 == 0 and 8 <= size <= 188 for size in sizes), (frames, sizes)
        assert sum(size - 1 for size in sizes) >= frames  # enough, whatever the split
        assert len(sizes) == -(-frames // 187)  # the fewest clips
    # boundaries on the summed seconds: 0.43 s segments do not drift a frame each
    bounds = segment_frames([Segment("a", 0.43)] * 50, 20.0)
    assert bounds[-1][1] == round(50 * 0.43 * 20) and all(end - start in (8, 9) for start, end in bounds)


def test_a_sequence_is_one_motion_of_the_segments_lengths(engine):
    seen = []
    result = generate_sequence(
        engine,
        [("a person walks forward", 2.0), ("waves", 1.55), ("walks", 12.0)],
        progress=lambda done, total: seen.append((done, total)),
    )
    assert seen == [(1, 3), (2, 3), (3, 3)]
    # frames to the nearest of the summed seconds (0, 2, 3.55, 15.55 s), not whole tokens
    assert [(s["start"], s["end"]) for s in result.segments] == [(0, 40), (40, 71), (71, 311)]
    assert result.joints.shape == (311, 22, 3) and np.isfinite(result.joints).all()
    # fitted once over the whole sequence: rigid bones everywhere, seams included
    from backend.motion.features import bone_lengths

    lengths = bone_lengths(result.joints.astype(np.float64))
    assert (lengths.max(axis=0) - lengths.min(axis=0))[1:].max() < 1e-3
    assert result.fit is not None


def test_a_sequence_can_be_cancelled_between_segments(engine):
    calls = iter([False, True])
    with pytest.raises(SequenceCancelled, match="before segment 1"):
        generate_sequence(engine, [("walks", 2.0), ("waves", 2.0)], cancelled=lambda: next(calls))


def test_sequence_files_read_seconds_and_prompts():
    text = "# my shot\n2.5\ta person walks forward\n\n3\tthen waves\n"
    assert read_sequence_file(text) == [Segment("a person walks forward", 2.5), Segment("then waves", 3.0)]
    with pytest.raises(SequenceError, match="line 1: expected seconds, a tab"):
        read_sequence_file("2.5 walks")
    with pytest.raises(SequenceError, match="line 2: 'two' is not a number"):
        read_sequence_file("1\twalks\ntwo\twaves")
    with pytest.raises(SequenceError, match="line 3: 0.1 s is shorter"):  # the line, not the segment's index
        read_sequence_file("1\twalks\n# then\n0.1\twaves")
    with pytest.raises(SequenceError, match="line 1: seconds must be a number, got nan"):
        read_sequence_file("nan\twalks")
