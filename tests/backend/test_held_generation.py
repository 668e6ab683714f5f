"""A generate request with its count held (backend.held_generation), on a tiny random bundle: the
decision, the length and the samples (the model's counts are benchmarks/counts_eval.py's). The
tiny bundle's length estimator gives 6.0-6.2 s for these prompts, so 9 s is a longer request."""

from __future__ import annotations

import numpy as np
import pytest

from backend.count_hold import STANDING, estimated_seconds
from backend.held_generation import generate_held


@pytest.fixture(scope="module")
def engine(tmp_path_factory, one_thread):
    from backend.service.engine import Engine
    from tests.backend.bundle_helpers import make_tiny_full_bundle

    engine = Engine(make_tiny_full_bundle(tmp_path_factory.mktemp("held")), device="cpu", batching=False)
    yield engine
    engine.close()


def test_the_public_estimate_is_the_length_generate_picks(engine):
    frames = engine.estimate_frames(["a person jumps twice", "a person walks"])
    unasked = engine.generate(["a person jumps twice", "a person walks"], seed=0)
    assert frames == [g.frames for g in unasked] and all(f % 4 == 0 for f in frames)
    assert estimated_seconds(engine, "a person jumps twice") == pytest.approx(frames[0] / 20)
    with pytest.raises(ValueError, match="text must be a non-empty string"):
        engine.estimate_frames(["   "])


def test_a_counted_prompt_asked_for_longer_than_its_estimate_is_held(engine):
    estimate = engine.estimate_frames(["a person jumps twice"])[0]
    assert estimate + 8 <= 180  # room for a hold within one clip's 9.8 s
    held = generate_held(engine, "a person jumps twice", seconds=9.0, seed=3, samples=2, rank=True)
    summary = held.summary()
    assert summary["held"] is True and summary["reason"].startswith("count: ")
    assert summary["estimated_seconds"] == pytest.approx(estimate / 20) and summary["requested_seconds"] == 9.0
    assert [(s["text"], s["start"], s["end"]) for s in summary["segments"]] == [
        ("a person jumps twice", 0, estimate),
        (STANDING, estimate, 180),
    ]
    generation = held.generation
    assert generation.frames == 180 and len(generation.samples) == 2
    assert sorted(s.seed for s in generation.samples) == [3, 4]
    matches = [s.match for s in generation.samples]
    assert matches == sorted(matches, reverse=True) and all(-1 <= m <= 1 for m in matches)  # ranked
    for sample in generation.samples:
        assert sample.joints.shape == (180, 22, 3) and np.isfinite(sample.joints).all()
        assert sample.fit is not None and sample.lock is not None
    # each sample is the count hold of its seed, exactly
    from backend.count_hold import generate_count_hold

    alone = generate_count_hold(engine, "a person jumps twice", 9.0, seed=4)
    by_seed = {s.seed: s for s in generation.samples}
    np.testing.assert_array_equal(by_seed[4].joints, alone.joints)


@pytest.mark.parametrize(
    "text,seconds,reason",
    [
        ("a person walks", 9.0, "no count or end: the prompt fills the time"),
        ("a person jumps twice", 6.4, "count: the request fits the estimate"),
    ],
)
def test_anything_else_is_exactly_todays_generation(engine, text, seconds, reason):
    held = generate_held(engine, text, seconds=seconds, seed=5)
    today = engine.generate([text], seconds=seconds, seed=5)[0]
    assert held.summary()["held"] is False and held.summary()["reason"].startswith(reason)
    assert held.generation.frames == today.frames
    np.testing.assert_array_equal(held.generation.samples[0].joints, today.samples[0].joints)
    assert held.generation.samples[0].match == pytest.approx(today.samples[0].match)


def test_no_length_asked_is_the_estimate_and_says_nothing_of_a_hold(engine):
    held = generate_held(engine, "a person jumps twice", seed=1)
    assert held.summary() is None and held.generation.frames == engine.estimate_frames(["a person jumps twice"])[0]


def test_bad_lengths_are_refused_as_generate_refuses_them(engine):
    with pytest.raises(ValueError, match="seconds: at most 9.8 s"):
        generate_held(engine, "a person jumps twice", seconds=12.0)
    with pytest.raises(ValueError, match="frames must be a multiple of 4"):
        generate_held(engine, "a person jumps twice", frames=50)
    with pytest.raises(ValueError, match="text must be a non-empty string"):
        generate_held(engine, "  ", seconds=4.0)
