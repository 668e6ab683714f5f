"""Reading the counts a prompt asks for, and the counter each needs."""

from __future__ import annotations

import pytest

from backend.prompt_counts import CountRequest, has_count, parse_count, parse_counts, split_clauses


@pytest.mark.parametrize(
    "prompt, action, count, side",
    [
        ("a person jumps twice", "jump", 2, None),
        ("a person claps three times", "clap", 3, None),
        ("a person kicks once with the left leg", "kick", 1, "left"),
        ("A man kicks with his right foot 2 times.", "kick", 2, "right"),
        ("someone does three jumps", "jump", 3, None),
        ("a person hops one time", "jump", 1, None),
        ("the person claps his hands four times", "clap", 4, None),
        ("a person performs two kicks with the right leg", "kick", 2, "right"),
        ("a person does a high kick with the left leg", "kick", 1, "left"),
        ("a person takes a jump", "jump", 1, None),
        ("someone claps twenty-one times", "clap", 21, None),
        ("a person jumps thrice", "jump", 3, None),
    ],
)
def test_one_counted_action(prompt, action, count, side):
    request = parse_count(prompt)
    assert (request.action, request.count, request.side) == (action, count, side)


@pytest.mark.parametrize(
    "prompt",
    [
        "a person jumps",
        "a person kicks",
        "a person claps",
        "a person walks forward",
        "a person does jumping jacks",
        "a person waves three times",
    ],
)
def test_no_count_a_counter_checks(prompt):
    assert parse_count(prompt) is None


def test_several_counted_actions_come_clause_by_clause():
    requests = parse_counts("a person jumps twice, then kicks once with the left leg and claps three times")
    assert requests == [
        CountRequest("jump", 2, None, "a person jumps twice"),
        CountRequest("kick", 1, "left", "kicks once with the left leg"),
        CountRequest("clap", 3, None, "claps three times"),
    ]
    with pytest.raises(ValueError, match="asks for 2 counted actions"):
        parse_count("a person jumps twice then claps once")


def test_up_and_down_is_one_clause_and_any_count_counts():
    assert split_clauses("a person jumps up and down, then walks back and forth") == [
        "a person jumps up and down",
        "walks back and forth",
    ]
    assert has_count("a person waves three times") and has_count("a person turns 90 degrees")
    assert has_count("a person jumps twice") and not has_count("a person jumps")


def test_a_prompt_must_be_text():
    with pytest.raises(ValueError, match="prompt must be a string"):
        parse_counts(3)
