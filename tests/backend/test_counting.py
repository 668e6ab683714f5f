"""The kinematic repetition counter: synthetic signals of known count, the procedural corpus's clips
(counts known by construction) and real mocap (when present)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from backend.motion.counting import (
    DEFAULT_THRESHOLDS,
    clap_frames,
    count_action,
    count_claps,
    count_holds,
    count_jumps,
    count_kicks,
    jump_frames,
    kick_frames,
    leg_length,
)
from tests.backend.gait_helpers import stand, walk

FPS = 20.0
ROOT = Path(__file__).resolve().parents[2]
CMU = ROOT.parent / "shared" / "data" / "cmu_kit14"
BANDAI = Path(
    os.environ.get(
        "LAMP_BANDAI_CONVERTED", ROOT.parent / "pipe" / "runs" / "pipeline-default" / "sources" / "bandai-namco"
    )
)


def bumps(frames: int, centres_s, height: float, width_s: float = 0.35) -> np.ndarray:
    """(T,) a sum of parabolic bumps of `height` metres, each `width_s` long, centred at the times given."""
    t = np.arange(frames) / FPS
    out = np.zeros(frames)
    for centre in centres_s:
        x = (t - centre) / (width_s / 2)
        out += height * np.clip(1 - x**2, 0, None)
    return out


def jumping(centres_s, height: float = 0.25, frames: int = 100, travel_speed: float = 0.0) -> np.ndarray:
    """A standing body thrown up rigidly (feet and all) at the given times; it drifts forward at
    `travel_speed` m/s."""
    joints = stand(frames, rise=bumps(frames, centres_s, height))
    joints[..., 2] += travel_speed * np.arange(frames)[:, None] / FPS
    return joints


def test_jumps_are_the_airborne_peaks_of_the_pelvis():
    for count in range(5):
        centres = [0.8 + 0.9 * i for i in range(count)]
        assert count_jumps(jumping(centres)) == count
    frames = jump_frames(jumping([1.0, 2.5]))
    np.testing.assert_array_equal(frames, [20, 50])  # the apexes


def test_a_bob_or_a_crouch_is_no_jump():
    # a 4 cm bob: the feet leave the floor by less than the lift margin (~5 cm on this leg)
    assert count_jumps(jumping([1.0, 2.0], height=0.03)) == 0
    # squatting: the pelvis goes down and up (a pelvis peak between two squats) with the feet down
    joints = stand(100)
    drop = bumps(100, [1.0, 2.5], 0.3, width_s=1.0)
    joints[:, [0, 1, 2, 3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21], 1] -= drop[:, None]
    assert count_jumps(joints) == 0


def test_fast_flights_are_running_strides_unless_they_rise_like_broad_jumps():
    leg = leg_length(stand(10))
    running = DEFAULT_THRESHOLDS.jump_max_froude_speed * np.sqrt(9.81 * leg) + 0.5  # m/s
    # a run's flight: the body rises ~8 cm (0.1 leg) while travelling fast
    assert count_jumps(jumping([1.0, 1.5, 2.0], height=0.09, travel_speed=running)) == 0
    assert count_jumps(jumping([1.0, 1.5, 2.0], height=0.09, travel_speed=0.5)) == 3  # slow: hops
    # a broad jump: fast too, but it rises by 0.3 leg with the feet together
    assert count_jumps(jumping([1.0, 2.2], height=0.3, travel_speed=running)) == 2


def clapping(closings_s, closest: float, frames: int = 80) -> np.ndarray:
    """A standing body whose wrists come together symmetrically in front of the chest at the given
    times, to `closest` shoulder widths apart, and 1.4 shoulder widths otherwise."""
    joints = stand(frames)
    width = np.linalg.norm(joints[0, 16] - joints[0, 17])
    apart = 1.4 - (1.4 - closest) * np.clip(bumps(frames, closings_s, 1.0, width_s=0.3), 0, 1)
    chest = 0.5 * (joints[:, 16] + joints[:, 17]) + np.array([0.0, -0.15, 0.3])
    across = (joints[0, 16] - joints[0, 17]) / width
    joints[:, 20] = chest + 0.5 * apart[:, None] * width * across
    joints[:, 21] = chest - 0.5 * apart[:, None] * width * across
    return joints


def test_claps_are_closings_of_the_hands_that_open_again():
    for count in range(5):
        assert count_claps(clapping([0.6 + 0.5 * i for i in range(count)], closest=0.15)) == count
    np.testing.assert_array_equal(clap_frames(clapping([1.0, 2.0], closest=0.15)), [20, 40])
    # hands that come within half a shoulder width (~17 cm) but do not meet: no clap
    assert count_claps(clapping([1.0, 2.0], closest=0.55)) == 0
    # hands held together (closed and never opened again): no clap
    held = clapping([], closest=1.4)
    held[:, 21] = held[:, 20] + np.array([0.05, 0.0, 0.0])
    assert count_claps(held) == 0


def kicking(times_s, side: str, height: float = 0.45, forward: float = 0.4, frames: int = 100) -> np.ndarray:
    """A standing body whose one foot (ankle and toe) rises `height` metres and moves `forward` metres
    ahead at the given times."""
    joints = stand(frames)
    lift = bumps(frames, times_s, 1.0, width_s=0.5)
    ankle, toe, knee = (7, 10, 4) if side == "left" else (8, 11, 5)
    for joint, share in ((ankle, 1.0), (toe, 1.0), (knee, 0.5)):
        joints[:, joint, 1] += share * height * lift
        joints[:, joint, 2] += share * forward * lift
    return joints


def test_kicks_are_counted_per_leg_in_front_of_the_body():
    joints = kicking([1.0, 2.5], "left")
    assert count_kicks(joints, "left") == 2 and count_kicks(joints, "right") == 0 and count_kicks(joints) == 2
    np.testing.assert_array_equal(kick_frames(joints, "left"), [20, 50])
    assert count_kicks(kicking([1.0], "right"), "right") == 1
    # a foot flicked up behind the body (a running heel) is no kick; nor is a step's low swing
    assert count_kicks(kicking([1.0, 2.5], "left", forward=-0.4)) == 0
    assert count_kicks(kicking([1.0, 2.5], "left", height=0.12)) == 0


def test_a_synthetic_walk_counts_nothing():
    joints = walk(160).joints
    assert (count_jumps(joints), count_claps(joints), count_kicks(joints)) == (0, 0, 0)


def test_count_holds_asks_for_the_exact_count_and_the_side():
    joints = kicking([1.0], "left")
    assert count_holds(joints, "kick", 1, "left")
    assert not count_holds(joints, "kick", 1, "right") and not count_holds(joints, "kick", 2, "left")
    both = kicking([1.0], "left") + kicking([2.5], "right") - stand(100)  # (the two lifts add)
    assert count_holds(both, "kick", 2) and not count_holds(both, "kick", 1, "left")
    assert count_holds(jumping([1.0, 2.0]), "jump", 2) and not count_holds(jumping([1.0, 2.0]), "jump", 3)
    assert count_action(jumping([1.0]), "jump") == 1


def test_bad_input_is_refused_naming_the_problem():
    with pytest.raises(ValueError, match=r"expected shape \(T, 22, 3\)"):
        count_jumps(np.zeros((10, 21, 3)))
    with pytest.raises(ValueError, match="at least 3 frames"):
        count_claps(np.zeros((2, 22, 3)))
    with pytest.raises(ValueError, match="NaN or inf"):
        count_jumps(np.full((10, 22, 3), np.nan))
    with pytest.raises(ValueError, match="fps must be a positive number"):
        count_jumps(stand(10), fps=0)
    with pytest.raises(ValueError, match="side must be 'left' or 'right'"):
        count_kicks(stand(10), "middle")
    with pytest.raises(ValueError, match="action must be one of"):
        count_action(stand(10), "wave")
    with pytest.raises(ValueError, match="count must be an integer"):
        count_holds(stand(10), "jump", 1.5)


# -- the procedural corpus: counts known by construction ----------------------------------------------
def _corpus(family: str, params: dict, seed: int) -> np.ndarray:
    from training.corpus.actions import Action, Sequence
    from training.corpus.synthesis.composer import synthesize

    return synthesize(Sequence((Action(family, params),)), np.random.default_rng(seed)).joints


@pytest.mark.parametrize("direction", ["in_place", "forward"])
def test_corpus_jumps_are_counted_exactly(direction):
    for count in (1, 2, 3, 4):
        for seed in range(3):
            joints = _corpus("jump", {"direction": direction, "count": count}, seed)
            assert count_jumps(joints) == count, (direction, count, seed)
            assert count_claps(joints) == 0 and count_kicks(joints) == 0


def test_corpus_claps_and_kicks_are_counted_exactly():
    for count in (1, 2, 3, 4, 5, 6):
        joints = _corpus("clap", {"count": count}, count)
        assert count_claps(joints) == count and count_jumps(joints) == 0
    for side in ("left", "right"):
        for count in (1, 2):
            for seed in range(3):
                assert count_holds(_corpus("kick", {"side": side, "count": count}, seed), "kick", count, side)


def test_corpus_locomotion_squats_and_waves_count_nothing():
    for seed, (family, params) in enumerate(
        [
            (gait, {"direction": "forward", "steps": 8, "speed": speed})
            for gait in ("walk", "jog", "run")
            for speed in ("slow", "normal", "fast")
        ]
        + [("squat", {"style": "crouch", "count": 2}), ("wave", {"side": "both", "count": 3})]
    ):
        joints = _corpus(family, params, seed)
        assert (count_jumps(joints), count_claps(joints), count_kicks(joints)) == (0, 0, 0), (family, params)


# -- real mocap ----------------------------------------------------------------------------------------
@pytest.mark.skipif(not (CMU / "new_joints").is_dir(), reason="../shared/data/cmu_kit14 is absent")
def test_real_cmu_walks_count_nothing():
    for name in ("CMU_07_03", "CMU_07_04", "CMU_07_05", "CMU_07_07", "CMU_07_08", "CMU_07_09", "CMU_07_11"):
        joints = np.load(CMU / "new_joints" / f"{name}.npy")
        assert (count_jumps(joints), count_claps(joints), count_kicks(joints)) == (0, 0, 0), name


@pytest.mark.skipif(
    not (BANDAI / "new_joints").is_dir(), reason="the converted Bandai Namco data is absent (set LAMP_BANDAI_CONVERTED)"
)
def test_real_bandai_walks_and_runs_do_not_jump_or_kick_and_kicks_count_per_leg():
    folder = BANDAI / "new_joints"
    for pattern, step in (
        ("dataset-1_walk_*", 1),
        ("dataset-*_walk-turn-left_*", 10),
        ("dataset-*_run_*", 3),
        ("*dash_*", 1),
    ):
        files = sorted(folder.glob(pattern))[::step]
        assert files, pattern
        jumps = [count_jumps(np.load(f)) for f in files]
        kicks = [count_kicks(np.load(f)) for f in files]
        # real runs: 2 of 634 clips show a slow flight the counter takes for a jump (a playful run)
        assert sum(j > 0 for j in jumps) <= 0.02 * len(files) and not any(kicks), pattern
    # the kick take (its first part: one kick; its second, "a few kicks": two) and its mirrored copy
    for part, count in (("p1", 1), ("p2", 2)):
        original = np.load(folder / f"dataset-1_kick_normal_001-{part}.npy")
        mirrored = np.load(folder / f"Mdataset-1_kick_normal_001-{part}.npy")
        assert (count_kicks(original, "left"), count_kicks(original, "right")) == (0, count)
        assert (count_kicks(mirrored, "left"), count_kicks(mirrored, "right")) == (count, 0)
