"""What "Continue action" and "In-between" send to /v1/inpaint and how the answer is spliced in
(numpy only): the kept frames come back exactly, ranges fit the backend's limits (whole 4-frame
tokens, T - 1 feature frames, at most 196 frames), bad requests name the problem."""

import numpy as np
import pytest

from lamp_blender import motion_edit


def _motion(frames, seed=0):
    return np.random.default_rng(seed).normal(size=(frames, 22, 3))


@pytest.mark.parametrize("frames, extra", [(80, 40), (190, 40), (7, 9)])
def test_continuation_keeps_the_input_and_adds_frames(frames, extra):
    joints = _motion(frames)
    plan = motion_edit.plan_continuation(joints, extra)
    assert plan.frames % 4 == 0 and plan.frames <= 196
    ((start, end),) = plan.keep
    assert start == 0 and end == len(plan.context) - 1  # within the context's T - 1 feature frames
    assert np.array_equal(plan.context, joints[plan.prefix :])
    answer = _motion(plan.frames, seed=1)
    edited = motion_edit.splice(joints, plan, answer)
    assert len(edited) == plan.prefix + plan.frames
    assert len(edited) > frames and len(edited) <= frames + extra
    assert np.array_equal(edited[: frames - 1], joints[: frames - 1])
    assert np.array_equal(edited[frames:], answer[len(plan.context) :])


def test_inbetween_regenerates_only_the_chosen_frames():
    joints = _motion(83)
    plan = motion_edit.plan_inbetween(joints, 20, 39)
    assert plan.frames == 80 and plan.keep == ((0, 20), (40, 80)) and plan.prefix == 0
    answer = _motion(plan.frames, seed=2)
    edited = motion_edit.splice(joints, plan, answer)
    assert edited.shape == joints.shape
    assert np.array_equal(edited[:20], joints[:20]) and np.array_equal(edited[40:], joints[40:])
    assert np.array_equal(edited[20:40], answer[20:40])


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda j: motion_edit.plan_inbetween(j, 2, 30), "at least 4 frames on either side"),
        (lambda j: motion_edit.plan_inbetween(j, 30, 78), "at least 4 frames on either side"),
        (lambda j: motion_edit.plan_inbetween(np.zeros((200, 22, 3)), 30, 40), "at most 196"),
        (lambda j: motion_edit.plan_continuation(j, 2), "continuation must be"),
        (lambda j: motion_edit.plan_continuation(j[:4], 40), "too short"),
        (lambda j: motion_edit.splice(j, motion_edit.plan_inbetween(j, 20, 30), j[:10]), "answered 10 frames"),
    ],
)
def test_bad_edits_are_refused(call, message):
    with pytest.raises(ValueError, match=message):
        call(_motion(80))
