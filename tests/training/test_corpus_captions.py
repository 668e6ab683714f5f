"""Captions of the embedded corpus: distinct, true of their parameters, mirrored consistently."""

from __future__ import annotations

import numpy as np
import pytest

from training.corpus.actions import Action, Sequence, param_space, sample_sequence
from training.corpus.captions import captions_for, mirror_caption, mirror_sequence, pos_tokens
from training.eval.caption_checks import Claim, parse_caption

FAMILY_TO_ACTION = {
    "stand": "idle",
    "turn": "turn",
    "jump": "jump",
    "wave": "wave",
    "raise_arms": "raise",
    "clap": "clap",
    "punch": "punch",
    "kick": "kick",
    "squat": "squat",
    "sit": "sit",
    "bow": "bow",
    "look_around": "look_around",
    "stretch": "stretch",
}


def claim_agrees(claim: Claim, action: Action) -> list[str]:
    """What the claim states that the action's parameters do not (empty: it agrees)."""
    p = dict(action.params)
    problems = []
    expected = FAMILY_TO_ACTION.get(action.family, action.family)
    if action.family == "walk":
        ok_action = claim.action == "walk"
    else:
        ok_action = claim.action == expected
    if not ok_action:
        return [f"action {claim.action} for family {action.family}"]
    if action.family in ("walk", "jog", "run"):
        d = p["direction"]
        if d in ("clockwise", "counterclockwise"):
            if claim.direction != "circle" or claim.rotation not in (None, d):
                problems.append(f"direction {claim.direction}/{claim.rotation} for {d}")
        elif claim.direction != d:
            problems.append(f"direction {claim.direction} for {d}")
        if claim.count not in (None, p["steps"]):
            problems.append(f"count {claim.count} for {p['steps']} steps")
    elif action.family == "turn":
        if claim.side not in (None, p["direction"]) or claim.angle not in (None, float(p["angle"])):
            problems.append(f"turn {claim.side} {claim.angle} for {p}")
    elif action.family == "jump":
        if claim.count not in (None, p["count"]) or claim.direction not in (None, p["direction"]):
            problems.append(f"jump {claim.count} {claim.direction} for {p}")
    elif action.family in ("wave", "raise_arms"):
        if claim.side != p["side"]:
            problems.append(f"side {claim.side} for {p['side']}")
    elif action.family in ("punch", "kick"):
        if claim.side != p["side"] or claim.count not in (None, p["count"]):
            problems.append(f"{claim.side} x{claim.count} for {p}")
    elif action.family in ("clap", "squat", "bow"):
        if claim.count not in (None, p["count"]):
            problems.append(f"count {claim.count} for {p['count']}")
    elif action.family == "look_around":
        if claim.side not in (None, p["first"]):
            problems.append(f"first side {claim.side} for {p['first']}")
    elif action.family == "sit":
        if not claim.stands_up:
            problems.append("sitting caption does not stand up again")
    return problems


def sample_sequences(n: int, seed: int = 0) -> list[Sequence]:
    rng = np.random.default_rng(seed)
    return [sample_sequence(rng) for _ in range(n)]


def every_single_action() -> list[Sequence]:
    """One sequence per family and value of each parameter (the others drawn)."""
    rng = np.random.default_rng(1)
    out = []
    for family, params in param_space().items():
        for name, values in params.items():
            for value in values:
                for _ in range(50):
                    drawn = {k: v[int(rng.integers(len(v)))] for k, v in params.items()}
                    drawn[name] = value
                    try:
                        out.append(Sequence((Action(family, drawn),)))
                        break
                    except ValueError:  # e.g. a circle with too few steps
                        continue
    return out


def test_at_least_three_distinct_captions_per_motion():
    for seq in sample_sequences(300):
        captions = captions_for(seq, np.random.default_rng(7))
        assert len(captions) >= 3
        assert len(set(captions)) == len(captions)
        for c in captions:
            assert c.endswith(".") and c == c.lower() and "#" not in c and "  " not in c


def test_captions_are_deterministic_for_a_generator_state():
    seqs = sample_sequences(20)
    a = [captions_for(s, np.random.default_rng(3)) for s in seqs]
    b = [captions_for(s, np.random.default_rng(3)) for s in seqs]
    c = [captions_for(s, np.random.default_rng(4)) for s in seqs]
    assert a == b
    assert a != c


@pytest.mark.parametrize(
    "seq", every_single_action(), ids=lambda s: f"{s.actions[0].family}-{dict(s.actions[0].params)}"
)
def test_single_action_captions_state_only_what_the_params_say(seq):
    rng = np.random.default_rng(11)
    for caption in captions_for(seq, rng, count=8):
        claims = parse_caption(caption)
        assert claims is not None and len(claims) == 1, caption
        assert claim_agrees(claims[0], seq.actions[0]) == [], caption


def test_composition_captions_state_the_actions_in_order():
    checked = 0
    for seq in sample_sequences(400, seed=5):
        if len(seq.actions) == 1:
            continue
        for caption in captions_for(seq, np.random.default_rng(checked)):
            claims = parse_caption(caption)
            assert claims is not None and len(claims) == len(seq.actions), caption
            for claim, action in zip(claims, seq.actions):
                assert claim_agrees(claim, action) == [], caption
            checked += 1
    assert checked > 500


def test_captions_vary_like_annotators():
    captions = [c for s in sample_sequences(300, seed=2) for c in captions_for(s, np.random.default_rng(0))]
    text = " ".join(captions)
    for subject in ("a person", "someone", "the man", "a woman", "a figure"):
        assert subject in text
    for connective in (", then ", " and then ", " after that, ", " before ", "after "):
        assert connective in text
    assert any(ch.isdigit() for ch in text) and " twice" in text and " three " in text
    assert "with his left hand" in text or "using the left arm" in text


def test_mirror_caption_is_an_involution_that_swaps_sides():
    assert mirror_caption("a person waves with his left hand, then turns right.") == (
        "a person waves with his right hand, then turns left."
    )
    assert mirror_caption("someone jogs in a counter-clockwise circle") == "someone jogs in a clockwise circle"
    assert mirror_caption("Left, RIGHT and left-handed") == "Right, LEFT and right-handed"
    assert mirror_caption("a person walks forward.") == "a person walks forward."
    for seq in sample_sequences(200, seed=9):
        for caption in captions_for(seq, np.random.default_rng(1)):
            assert mirror_caption(mirror_caption(caption)) == caption
            if "left" in caption or "right" in caption or "clockwise" in caption:
                assert mirror_caption(caption) != caption


def test_mirrored_captions_describe_the_mirrored_parameters():
    for seq in sample_sequences(200, seed=4):
        mirrored = mirror_sequence(seq)
        assert mirror_sequence(mirrored) == seq
        for caption in captions_for(seq, np.random.default_rng(2)):
            claims = parse_caption(mirror_caption(caption))
            assert claims is not None and len(claims) == len(seq.actions)
            for claim, action in zip(claims, mirrored.actions):
                assert claim_agrees(claim, action) == [], mirror_caption(caption)


def test_pos_tokens_are_lower_case_word_tag_pairs():
    tokens = pos_tokens("A person walks forward, then claps his hands 3 times.")
    assert tokens == [
        "a/DET",
        "person/NOUN",
        "walk/VERB",
        "forward/ADV",
        "then/ADV",
        "clap/VERB",
        "his/PRON",
        "hand/NOUN",
        "3/NUM",
        "time/NOUN",
    ]


def test_captions_are_true_of_the_synthesized_motion():
    """Besides by construction, every caption is measured true by the caption checkers, on the
    motion and (mirrored) on its mirror, for single actions and sequences alike."""
    from backend.motion.mirror import mirror_joints
    from training.corpus.actions import synthesize
    from training.eval.caption_checks import check_caption

    rng = np.random.default_rng(31)
    for i in range(60):
        seq = sample_sequence(rng)
        motion = synthesize(seq, np.random.default_rng(i), "t2m")
        segments = [(a, b) for _, a, b in motion.segments]
        for caption in captions_for(seq, np.random.default_rng(i)):
            assert check_caption(motion.joints, caption, segments=segments).passed, caption
            assert check_caption(mirror_joints(motion.joints), mirror_caption(caption), segments=segments).passed, (
                caption
            )
