"""The caption checkers: true on every corpus caption they apply to, false on mismatched pairs."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from backend.motion.features import features_from_joints, joints_from_features
from backend.motion.mirror import mirror_joints
from backend.motion.skeleton import KIT, T2M
from training.corpus.actions import Action, Sequence, sample_sequence, synthesize
from training.corpus.captions import captions_for, mirror_caption
from training.eval.caption_checks import body_roles, check_caption, parse_caption

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def as_written(joints: np.ndarray, skeleton: str = "t2m") -> np.ndarray:
    """The joints a corpus file holds: recovered from the features, as HumanML3D's new_joints."""
    return joints_from_features(features_from_joints(joints, skeleton), skeleton)


def clip(family: str, seed: int = 0, skeleton: str = "t2m", **params) -> np.ndarray:
    return as_written(
        synthesize(Sequence((Action(family, params),)), np.random.default_rng(seed), skeleton).joints, skeleton
    )


@pytest.fixture(scope="module")
def single_action_sample():
    """A few hundred single-action corpus motions (as written) with their captions."""
    rng = np.random.default_rng(2024)
    sample = []
    for i in range(320):
        seq = sample_sequence(rng, num_actions=1)
        motion = synthesize(seq, np.random.default_rng(i), "t2m")
        sample.append((seq, as_written(motion.joints), captions_for(seq, np.random.default_rng(i))))
    return sample


def test_checkers_pass_every_single_action_caption_of_the_corpus(single_action_sample):
    covered, failures = Counter(), []
    for seq, joints, captions in single_action_sample:
        family = seq.actions[0].family
        # the clip and its mirrored copy (M-file) with the mirrored captions
        for js, texts in ((joints, captions), (mirror_joints(joints), [mirror_caption(c) for c in captions])):
            for caption in texts:
                result = check_caption(js, caption)
                assert result.applies, caption  # the grammar reads every corpus caption
                covered[family] += 1
                if not result.passed:
                    failures.append((caption, seq.key(), result.details))
    print("captions checked per family:", dict(sorted(covered.items())))
    assert not failures, failures[:5]
    assert set(covered) == {
        "stand",
        "walk",
        "jog",
        "run",
        "turn",
        "jump",
        "wave",
        "raise_arms",
        "clap",
        "punch",
        "kick",
        "squat",
        "sit",
        "bow",
        "look_around",
        "stretch",
    }
    assert min(covered.values()) >= 20


def test_checkers_pass_compositions_on_their_segments_and_by_search():
    rng = np.random.default_rng(77)
    checked = 0
    for i in range(40):
        seq = sample_sequence(rng, num_actions=int(rng.integers(2, 4)))
        motion = synthesize(seq, np.random.default_rng(i), "t2m")
        joints = as_written(motion.joints)
        segments = [(a, min(b, len(joints))) for _, a, b in motion.segments]
        for caption in captions_for(seq, np.random.default_rng(i), count=3):
            assert check_caption(joints, caption, segments=segments).passed, caption
            checked += 1
        assert check_caption(joints, captions_for(seq, np.random.default_rng(i), count=1)[0]).passed
    assert checked == 120


def test_mirrored_sides_fail_on_the_unmirrored_clip(single_action_sample):
    """Every caption whose claims change under mirroring is false of the clip it was not made for."""
    tried = 0
    for seq, joints, captions in single_action_sample:
        for caption in captions:
            flipped = mirror_caption(caption)
            if [c.as_dict() for c in parse_caption(flipped)] == [c.as_dict() for c in parse_caption(caption)]:
                continue  # nothing sided in it ("turns around", "waves both hands")
            assert not check_caption(joints, flipped).passed, (flipped, seq.key())
            tried += 1
    assert tried > 200


MISMATCHES = [
    (("jump", dict(direction="in_place", count=2)), "a person walks backward."),
    (("jump", dict(direction="in_place", count=3)), "a person jumps twice."),
    (("jump", dict(direction="in_place", count=3)), "a person jumps four times."),
    (("jump", dict(direction="forward", count=2)), "a person jumps twice in place."),
    (("wave", dict(side="right", count=3)), "a person waves with the left hand."),
    (("wave", dict(side="right", count=3)), "someone waves with both hands."),
    (("wave", dict(side="left", count=3)), "a person raises his left arm."),
    (("raise_arms", dict(side="right", hold=1.0)), "a person waves with the right hand."),
    (("raise_arms", dict(side="both", hold=1.0)), "a person raises his right arm."),
    (("walk", dict(direction="forward", speed="normal", steps=6)), "a person walks backward."),
    (("walk", dict(direction="forward", speed="normal", steps=6)), "a person runs forward."),
    (("walk", dict(direction="forward", speed="normal", steps=6)), "a person takes four steps forward."),
    (("walk", dict(direction="left", speed="normal", steps=4)), "a person walks sideways to the right."),
    (("run", dict(direction="forward", speed="fast", steps=6)), "a person walks forward."),
    (("jog", dict(direction="clockwise", speed="normal", steps=10)), "a person jogs in a counter-clockwise circle."),
    (("jog", dict(direction="clockwise", speed="normal", steps=10)), "a person jogs forward."),
    (("turn", dict(direction="left", angle=90)), "a person turns right."),
    (("turn", dict(direction="left", angle=90)), "a person turns around."),
    (("turn", dict(direction="right", angle=180)), "a person turns 90 degrees to the right."),
    (("clap", dict(count=3)), "a person claps twice."),
    (("punch", dict(side="right", count=2)), "a person punches with the left hand."),
    (("punch", dict(side="right", count=2)), "a person punches three times with the right hand."),
    (("kick", dict(side="left", count=1)), "a person kicks with the right leg."),
    (("kick", dict(side="left", count=1)), "a person kicks twice with the left leg."),
    (("squat", dict(style="squat", count=1)), "a person sits down on the floor and stands up."),
    (("squat", dict(style="squat", count=2)), "a person squats three times."),
    (("sit", dict(hold=1.0)), "a person squats down and stands up."),
    (("bow", dict(depth="deep", count=1)), "a person stands still."),
    (("bow", dict(depth="deep", count=1)), "a person bows twice."),
    (("stand", dict(duration=3.0)), "a person jumps once."),
    (("stand", dict(duration=3.0)), "a person walks forward."),
    (("look_around", dict(first="left")), "a person looks to the right and then to the left."),
    (("stretch", dict(hold=1.0)), "a person claps once."),
]


@pytest.mark.parametrize("spec, caption", MISMATCHES, ids=[c for _, c in MISMATCHES])
def test_checkers_fail_mismatched_pairs(spec, caption):
    family, params = spec
    for seed in range(3):
        result = check_caption(clip(family, seed, **params), caption)
        assert result.applies, caption
        assert not result.passed, (caption, result.details)


def test_kit_clips_are_measured_through_the_skeletons_roles():
    roles = body_roles(KIT)
    assert (roles.l_wrist, roles.r_wrist, roles.head) == (10, 7, 4)
    assert (body_roles(T2M).l_wrist, body_roles(T2M).r_wrist) == (20, 21)
    rng = np.random.default_rng(3)
    for i in range(40):
        seq = sample_sequence(rng, num_actions=1)
        joints = as_written(synthesize(seq, np.random.default_rng(i), "kit").joints, "kit")
        for caption in captions_for(seq, np.random.default_rng(i), count=3):
            assert check_caption(joints, caption, skeleton="kit").passed, caption
    jump = clip("jump", 0, "kit", direction="in_place", count=3)
    assert not check_caption(jump, "a person jumps twice.", skeleton="kit").passed


def test_grammar_reads_human_paraphrases_and_declines_the_unknown():
    cases = {
        "A man hops up and down 3 times.": [("jump", dict(count=3))],
        "the person strolls forwards slowly": [("walk", dict(direction="forward"))],
        "someone jogs around in a circle, counterclockwise": [
            ("jog", dict(direction="circle", rotation="counterclockwise"))
        ],
        "a person turns to their right by ninety degrees": [("turn", dict(side="right", angle=90.0))],
        "a person waves hello using his right hand and then claps": [("wave", dict(side="right")), ("clap", {})],
        "after squatting down, the woman gets back up and kicks with her left foot": [
            ("squat", dict(stands_up=True)),
            ("kick", dict(side="left")),
        ],
        "somebody punches twice before walking backwards": [
            ("punch", dict(count=2)),
            ("walk", dict(direction="backward")),
        ],
        "a figure sits on the ground then stands up": [("sit", dict(stands_up=True))],
    }
    for caption, expected in cases.items():
        claims = parse_caption(caption)
        assert claims is not None and [c.action for c in claims] == [a for a, _ in expected], caption
        for claim, (_, fields) in zip(claims, expected):
            for name, value in fields.items():
                assert getattr(claim, name) == value, (caption, name)
    joints = clip("stand", 0, duration=2.0)
    for caption in ("a person dances.", "someone plays the guitar", "", "the man stands up"):
        result = check_caption(joints, caption)
        assert not result.applies and not result.passed, caption


def test_bad_joints_are_refused_with_a_clear_message():
    with pytest.raises(ValueError, match="joints"):
        check_caption(np.zeros((10, 21, 3)), "a person walks forward.")
    bad = np.zeros((10, 22, 3))
    bad[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        check_caption(bad, "a person walks forward.")


def test_real_walks_pass_the_walk_check():
    """Real CMU walks (HumanML3D-processed) are measured as walking forward."""
    data = SHARED_DATA / "cmu_kit14"
    if not data.is_dir():
        pytest.skip(f"reference data not found at {data}")
    walks = [n for n in ("CMU_07_03", "CMU_07_04", "CMU_07_05", "CMU_07_07", "CMU_07_08", "CMU_07_09", "CMU_07_11")]
    for name in walks:
        joints = np.load(data / "new_joints" / f"{name}.npy")
        assert check_caption(joints, "a person walks forward.").passed, name
        assert not check_caption(joints, "a person walks backward.").passed, name
        assert not check_caption(joints, "a person jumps twice.").passed, name
