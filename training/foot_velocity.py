"""World-space foot velocity of HumanML3D features, differentiably, and the loss built on it.

A feature vector keeps the feet root-relative (positions in the root's facing frame) and the root
as velocities, so a decoder can be close on every feature and still glide: a foot whose relative
position moves backwards slower than the root moves forwards slides on the floor. Planted feet then
slide although the features match to a few millimetres, and the foot lock, which pins only feet
slower than a real stance's 90th percentile, leaves them. The loss compares the world-space step of
each foot joint between frames, the quantity sliding is measured in, with the data's own (MDM's
foot-contact and velocity terms judge the same thing; this one needs no contact labels).

The world step of joint j from frame t to t+1 is

    R(t+1)^-1 p_j(t+1) - R(t)^-1 p_j(t) + R(t+1)^-1 v(t)

with p_j the root-relative position, v the root's XZ velocity of frame t and R(t) the rotation
about +Y by twice the summed half-angle velocities of frames < t (`backend.motion.features.
recover_root`), so no position needs integrating: only the angle is summed.
"""

from __future__ import annotations

import torch

from backend.motion.features import FeatureLayout
from backend.motion.skeleton import Skeleton


def _rotate_back(x: torch.Tensor, z: torch.Tensor, half_angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The XZ vector rotated by the inverse of the root rotation with this half-angle (qinv(R) v)."""
    cos, sin = torch.cos(2 * half_angle), torch.sin(2 * half_angle)
    return cos * x - sin * z, sin * x + cos * z


def foot_steps(features: torch.Tensor, skeleton: Skeleton) -> torch.Tensor:
    """(B, T-1, 4, 2): the horizontal world-space step (metres) of the ankles and toes (left ankle,
    left toe, right ankle, right toe) from each frame to the next, of unnormalised features (B, T, D)."""
    layout = FeatureLayout(skeleton.num_joints)
    half_angle = torch.cumsum(torch.nn.functional.pad(features[..., :-1, 0], (1, 0)), dim=-1)
    joints = [*skeleton.left_foot, *skeleton.right_foot]
    relative = features[..., layout.positions].unflatten(-1, (skeleton.num_joints - 1, 3))[
        ..., [j - 1 for j in joints], :
    ]
    angle = half_angle[..., None]
    x, z = _rotate_back(relative[..., 0], relative[..., 2], angle)
    root_x, root_z = _rotate_back(features[..., :-1, 1], features[..., :-1, 2], half_angle[..., 1:])
    step_x = x[..., 1:, :] - x[..., :-1, :] + root_x[..., None]
    step_z = z[..., 1:, :] - z[..., :-1, :] + root_z[..., None]
    return torch.stack([step_x, step_z], dim=-1)


def foot_velocity_loss(
    prediction: torch.Tensor, target: torch.Tensor, frame_mask: torch.Tensor, skeleton: Skeleton
) -> torch.Tensor:
    """Mean absolute difference (m/s) of the feet's world-space horizontal velocities, over frame
    pairs whose both frames are valid; features unnormalised (B, T, D), frame_mask (B, T)."""
    error = (foot_steps(prediction.float(), skeleton) - foot_steps(target.float(), skeleton)).norm(dim=-1)
    mask = frame_mask.to(error.dtype)
    valid = (mask[:, 1:] * mask[:, :-1])[..., None]
    return (error * valid).sum() * skeleton.fps / (valid.sum() * error.shape[-1]).clamp(min=1)
