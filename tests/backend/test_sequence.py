"""Sequences of prompts made into one continuous motion."""

from __future__ import annotations

import numpy as np
import pytest

from backend.sequence import (BLEND_FRAMES, MAX_SEGMENTS, Segment, SequenceCancelled, SequenceError, blend_seam,
                              generate_sequence, read_sequence_file, validate_segments)


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    from backend.engine import Engine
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
    previous = np.cumsum(np.full((10, 22, 3), 0.05), axis=0)  # constant velocity 0.05 per frame
    jump = previous[-1] + 0.3 + np.cumsum(np.full((12, 22, 3), 0.05), axis=0)  # jumps 30 cm ahead
    blended = blend_seam(previous, jump)
    np.testing.assert_allclose(blended[0], 2 * previous[-1] - previous[-2])
    np.testing.assert_allclose(blended[BLEND_FRAMES:], jump[BLEND_FRAMES:])  # the correction fades out
    steps = np.linalg.norm(np.diff(np.concatenate([previous, blended]), axis=0), axis=-1)
    step, jump_size = np.linalg.norm([0.05] * 3), np.linalg.norm([0.3] * 3)
    # the seam's jump is spread over the blend: no frame moves more than a step and a share of it
    assert steps.max() <= step + jump_size / BLEND_FRAMES + 1e-9
    raw = np.linalg.norm(np.diff(np.concatenate([previous, jump]), axis=0), axis=-1)
    assert raw.max() >= jump_size


def test_a_sequence_is_one_motion_of_the_segments_lengths(engine):
    seen = []
    result = generate_sequence(engine, [("a person walks forward", 2.0), ("waves", 1.6), ("walks", 12.0)],
                               progress=lambda done, total: seen.append((done, total)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    assert [(s["start"], s["end"]) for s in result.segments] == [(0, 40), (40, 72), (72, 312)]
    assert result.joints.shape == (312, 22, 3) and np.isfinite(result.joints).all()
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
