"""Retiming a motion (backend.motion.tempo): the same movement in fewer or more frames."""

from __future__ import annotations

import numpy as np
import pytest

from backend.motion.features import features_from_joints, joints_from_features
from backend.motion.tempo import retime_features, retime_joints, retimed_length
from training.corpus.actions import Action, Sequence, synthesize
from training.eval.caption_checks import check_caption


def _features(family: str, seed: int = 0, skeleton: str = "t2m", **params) -> np.ndarray:
    motion = synthesize(Sequence((Action(family, params),)), np.random.default_rng(seed), skeleton)
    return features_from_joints(motion.joints, skeleton)


def test_retime_joints_keeps_the_ends_and_interpolates_between():
    joints = np.random.default_rng(0).normal(size=(11, 22, 3))
    slower = retime_joints(joints, 0.5)
    assert slower.shape == (22, 22, 3)
    assert np.allclose(slower[0], joints[0]) and np.allclose(slower[-1], joints[-1])
    faster = retime_joints(joints, 2.0, frames=6)  # every other frame exactly
    assert np.allclose(faster, joints[::2])
    assert retimed_length(100, 1.25) == 80 and retimed_length(100, 0.8) == 125


@pytest.mark.parametrize("skeleton", ["t2m", "kit"])
def test_speed_one_returns_the_features(skeleton):
    features = _features("wave", skeleton=skeleton, side="right", count=3)
    same = retime_features(features, 1.0, skeleton)
    assert same.shape == features.shape
    assert np.abs(same - features).max() < 1e-4


@pytest.mark.parametrize("speed", [0.8, 1.25])
def test_a_retimed_clip_keeps_its_counts_and_its_path(speed):
    for family, params, caption in (
        ("clap", {"count": 4}, "a person claps four times."),
        ("jump", {"count": 2, "direction": "forward"}, "a person jumps forward twice."),
        ("walk", {"steps": 6, "direction": "forward", "speed": "slow"}, "a person walks forward six steps slowly."),
    ):
        features = _features(family, **params)
        retimed = retime_features(features, speed)
        assert len(retimed) == retimed_length(len(features), speed)
        before, after = joints_from_features(features), joints_from_features(retimed)
        assert check_caption(after, caption).passed, (family, speed)
        # the same path: the root ends where it ended
        assert np.linalg.norm(after[-1, 0] - before[-1, 0]) < 0.02
        # and the root covers speed times as far per frame
        step_before = np.linalg.norm(np.diff(before[:, 0, [0, 2]], axis=0), axis=1).sum() / len(before)
        step_after = np.linalg.norm(np.diff(after[:, 0, [0, 2]], axis=0), axis=1).sum() / len(after)
        if family != "clap":
            assert step_after == pytest.approx(step_before * speed, rel=0.1)


@pytest.mark.parametrize("speed", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_speeds_are_refused(speed):
    with pytest.raises(ValueError, match="speed must be a positive number"):
        retime_features(_features("clap", count=1), speed)


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="joints must have shape"):
        retime_joints(np.zeros((1, 22, 3)), 1.0)
    with pytest.raises(ValueError, match="features must have shape"):
        retime_features(np.zeros((10, 5)), 1.0)
    with pytest.raises(ValueError, match="at least 2 frames"):
        retime_features(np.zeros((1, 263)), 1.0)
