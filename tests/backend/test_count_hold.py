"""Counts that hold whatever the length: the reading of a prompt's end, the plan, and the generation
through backend.sequence (on a tiny random bundle: the wiring, not the model's counts; those are
benchmarks/counts_eval.py's)."""

from __future__ import annotations

import numpy as np
import pytest

import backend.count_hold as count_hold
from backend.count_hold import LYING, SITTING, STANDING, generate_count_hold, plan_count_hold, prompt_end
from backend.sequence import Segment, SequenceCancelled


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    from backend.service.engine import Engine
    from tests.backend.bundle_helpers import make_tiny_full_bundle

    engine = Engine(make_tiny_full_bundle(tmp_path_factory.mktemp("hold")), device="cpu", batching=False)
    yield engine
    engine.close()


@pytest.mark.parametrize(
    "prompt, reason, end",
    [
        ("a person jumps twice", "count", STANDING),
        ("a person kicks once with the left leg", "count", STANDING),
        ("a person waves three times", "count", STANDING),
        ("a person jumps twice and then walks forward", "count", "a person walks forward"),
        ("a person jumps twice, then he is walking", "count", "a person is walking"),
        ("a person walks and then stops", "end", STANDING),
        ("a person sits down", "single action", SITTING),
        ("a person walks forward and sits down", "single action", SITTING),
        ("a person sits down then stands up", "single action", STANDING),
        ("a person lies down", "single action", LYING),
        ("a person turns around", "single action", STANDING),
        ("a person jumps", "single action", STANDING),
    ],
)
def test_bounded_prompts_and_their_end_states(prompt, reason, end):
    assert prompt_end(prompt) == count_hold.PromptEnd(True, reason, end)


@pytest.mark.parametrize(
    "prompt",
    [
        "a person walks forward",
        "a person dances",
        "a person waves",
        "a person claps",
        "someone is running",
        "a person jumps around",
        "a person jumps up and down",
        "a person kicks repeatedly",
        "a person stands still",
    ],
)
def test_continuous_prompts_fill_the_time(prompt):
    assert prompt_end(prompt) == count_hold.PromptEnd(False, "continuous", None)


def test_the_plan_holds_a_count_only_when_the_request_is_longer_than_the_estimate():
    held = plan_count_hold("a person jumps twice", 2.6, 6.0)
    assert held.held and held.segments == (Segment("a person jumps twice", 2.6), Segment(STANDING, 3.4))
    # the two segments are whole tokens summing to the request's frames
    odd = plan_count_hold("a person jumps twice", 2.63, 6.07)
    assert [round(s.seconds * 20) for s in odd.segments] == [52, 68]
    assert plan_count_hold("a person jumps twice", 2.6, 2.8).segments == (Segment("a person jumps twice", 2.8),)
    assert not plan_count_hold("a person jumps twice", 2.6, 2.0).held
    walking = plan_count_hold("a person walks", 2.6, 30.0)
    assert not walking.held and walking.segments == (Segment("a person walks", 30.0),)
    assert "fills the time" in walking.reason


def test_bad_plans_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="requested_seconds must be a positive number"):
        plan_count_hold("a person jumps twice", 2.6, -1)
    with pytest.raises(ValueError, match="estimated_seconds must be a positive number"):
        plan_count_hold("a person jumps twice", float("nan"), 6)
    with pytest.raises(ValueError, match="more than the 300 s"):
        plan_count_hold("a person jumps twice", 2.6, 301)
    with pytest.raises(ValueError, match="prompt must not be empty"):
        plan_count_hold("  ", 2.6, 6)


def test_the_estimate_is_the_length_generate_picks(engine):
    unasked = engine.generate(["a person jumps twice"], seed=0)[0]
    assert count_hold.estimated_seconds(engine, "a person jumps twice") == pytest.approx(unasked.frames / 20)


def test_a_held_count_is_the_prompt_at_its_estimate_then_its_end_state(engine, monkeypatch):
    monkeypatch.setattr(count_hold, "estimated_seconds", lambda engine, prompt: 2.0)
    seen = []
    result = generate_count_hold(engine, "a person jumps twice", 6.0, seed=3, progress=lambda *a: seen.append(a))
    assert result.plan.held and seen == [(1, 2), (2, 2)]
    assert result.joints.shape == (120, 22, 3) and np.isfinite(result.joints).all()
    assert [(s["text"], s["start"], s["end"]) for s in result.segments] == [
        ("a person jumps twice", 0, 40),
        (STANDING, 40, 120),
    ]
    assert result.fit is not None and result.lock is not None
    # the same seed makes the same motion
    again = generate_count_hold(engine, "a person jumps twice", 6.0, seed=3)
    np.testing.assert_array_equal(again.joints, result.joints)


def test_an_unheld_prompt_is_exactly_todays_generation(engine, monkeypatch):
    monkeypatch.setattr(count_hold, "estimated_seconds", lambda engine, prompt: 2.0)
    result = generate_count_hold(engine, "a person walks", 4.0, seed=5)
    today = engine.generate(["a person walks"], seconds=4.0, seed=5)[0].samples[0]
    assert not result.plan.held
    np.testing.assert_array_equal(result.joints, today.joints)
    assert result.segments == [{"text": "a person walks", "start": 0, "end": 80, "seconds": 4.0}]
    # longer than one clip: through the sequence, still one segment of the prompt
    long = generate_count_hold(engine, "a person walks", 12.0, seed=5)
    assert long.joints.shape == (240, 22, 3) and [s["text"] for s in long.segments] == ["a person walks"]


def test_a_held_count_can_be_cancelled(engine, monkeypatch):
    monkeypatch.setattr(count_hold, "estimated_seconds", lambda engine, prompt: 2.0)
    answers = iter([False, True])
    with pytest.raises(SequenceCancelled, match="before segment 1"):
        generate_count_hold(engine, "a person jumps twice", 6.0, cancelled=lambda: next(answers))
    with pytest.raises(SequenceCancelled, match="before segment 0"):
        generate_count_hold(engine, "a person walks", 4.0, cancelled=lambda: True)
