"""The decoder refinement's world-space foot velocity: the same steps as the numpy recovery."""

import numpy as np
import pytest
import torch

from backend.motion.features import joints_from_features
from backend.motion.skeleton import get_skeleton
from training.foot_velocity import foot_steps, foot_velocity_loss


@pytest.mark.parametrize("name", ["t2m", "kit"])
def test_foot_steps_are_the_recovered_joints_steps(name):
    skeleton = get_skeleton(name)
    rng = np.random.default_rng(0)
    features = rng.normal(0, 0.3, (2, 30, skeleton.feature_dim))
    features[..., 0] = rng.normal(0, 0.2, (2, 30))  # turning, so the rotation matters
    joints = joints_from_features(features, name)
    feet = [*skeleton.left_foot, *skeleton.right_foot]
    expected = np.diff(joints[:, :, feet][..., [0, 2]], axis=1)
    got = foot_steps(torch.from_numpy(features), skeleton).numpy()
    assert got.shape == (2, 29, 4, 2)
    np.testing.assert_allclose(got, expected, atol=1e-10)


def test_the_loss_sees_a_gliding_foot_that_the_feature_error_barely_shows():
    skeleton = get_skeleton("t2m")
    frames = 40
    target = np.zeros((1, frames, skeleton.feature_dim))
    target[..., 2] = 0.05  # the root walks +Z at 1 m/s
    positions = target[..., 4 : 4 + 21 * 3].reshape(1, frames, 21, 3)
    ankle = skeleton.left_foot[0] - 1
    positions[0, :, ankle, 2] = 0.3 - 0.05 * np.arange(frames)  # a planted ankle, moving back in the root frame
    target[..., 4 : 4 + 21 * 3] = positions.reshape(1, frames, -1)
    gliding = target.copy()
    gliding[..., 4 + ankle * 3 + 2] += 0.01 * np.arange(frames)  # 0.2 m/s of slide
    mask = torch.ones(1, frames, dtype=torch.bool)
    same = foot_velocity_loss(torch.from_numpy(target), torch.from_numpy(target), mask, skeleton)
    slide = foot_velocity_loss(torch.from_numpy(gliding), torch.from_numpy(target), mask, skeleton)
    assert same.item() == 0.0
    assert slide.item() == pytest.approx(0.2 / 4)  # one of the four foot joints off by 0.2 m/s
    half = mask.clone()
    half[0, 20:] = False  # padded frames do not count
    assert foot_velocity_loss(torch.from_numpy(gliding), torch.from_numpy(target), half, skeleton).item() == (
        pytest.approx(0.2 / 4)
    )
