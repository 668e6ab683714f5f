"""Joint-motion edits for "Continue action" and "In-between" (numpy only, HumanML3D Y-up metres).

The backend's /v1/inpaint keeps the tokens of given [start, end) frame ranges of an input motion and
generates the rest; it places its answer back where the input was (a turn about Y and a shift, fitted
on the kept frames). These helpers say what to send for an edit and splice the answer into the action:
the kept frames are taken from the input exactly, so only the regenerated frames change.

The backend works in 4-frame tokens, encodes T frames as T - 1 feature frames, and takes at most 196.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .limits import MAX_FRAMES, TOKEN_FRAMES


@dataclass(frozen=True)
class InpaintPlan:
    """What to send and how to splice the answer: `context` (C, 22, 3) of the input is sent with
    `keep` [start, end) frame ranges and `frames` output frames; the edited motion is
    input[:prefix] + the answer (kept frames restored) + context[frames:] when the answer is shorter."""

    context: np.ndarray
    keep: tuple[tuple[int, int], ...]
    frames: int
    prefix: int


def plan_continuation(joints: np.ndarray, extra_frames: int, max_frames: int = MAX_FRAMES) -> InpaintPlan:
    """Continue (T, 22, 3) `joints` by about `extra_frames` (the total is cut to whole tokens): the
    last frames that fit in `max_frames` together with the new ones are sent as context and kept."""
    joints = _checked(joints)
    if not TOKEN_FRAMES <= extra_frames <= max_frames - 2 * TOKEN_FRAMES:
        raise ValueError(
            f"the continuation must be {TOKEN_FRAMES} to {max_frames - 2 * TOKEN_FRAMES} frames; got {extra_frames}"
        )
    context_frames = min(len(joints), max_frames - extra_frames)
    if context_frames <= TOKEN_FRAMES:
        raise ValueError(f"the action is too short to continue ({len(joints)} frames; more than {TOKEN_FRAMES} needed)")
    total = (context_frames + extra_frames) // TOKEN_FRAMES * TOKEN_FRAMES
    return InpaintPlan(
        joints[len(joints) - context_frames :], ((0, context_frames - 1),), total, len(joints) - context_frames
    )


def plan_inbetween(joints: np.ndarray, first: int, last: int, max_frames: int = MAX_FRAMES) -> InpaintPlan:
    """Regenerate frames first..last (inclusive, 0-based) of (T, 22, 3) `joints`, keeping the rest."""
    joints = _checked(joints)
    count = len(joints)
    if count > max_frames:
        raise ValueError(f"in-between works on actions of at most {max_frames} frames; this one has {count}")
    if not TOKEN_FRAMES <= first <= last < count - 1 - TOKEN_FRAMES:
        raise ValueError(
            f"the frames to regenerate must leave at least {TOKEN_FRAMES} frames on either side "
            f"(frames {TOKEN_FRAMES + 1} to {count - 1 - TOKEN_FRAMES} of this {count}-frame action); "
            f"got {first + 1} to {last + 1}"
        )
    frames = (count - 1) // TOKEN_FRAMES * TOKEN_FRAMES
    return InpaintPlan(joints, ((0, first), (last + 1, min(count - 1, frames))), frames, 0)


def splice(joints: np.ndarray, plan: InpaintPlan, answer: np.ndarray) -> np.ndarray:
    """(T', 22, 3) the edited motion from the backend's `answer` (plan.frames, 22, 3)."""
    joints, answer = _checked(joints), _checked(answer)
    if len(answer) < plan.frames:
        raise ValueError(f"the backend answered {len(answer)} frames; {plan.frames} were asked for")
    edited = np.array(answer[: plan.frames], dtype=np.float64)
    for start, end in plan.keep:
        edited[start:end] = plan.context[start:end]
    tail = plan.context[plan.frames :]  # in-between: the frames past the last whole token
    return np.concatenate([joints[: plan.prefix], edited, tail], axis=0)


def _checked(joints) -> np.ndarray:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[2] != 3 or len(joints) < 2:
        raise ValueError(f"joints must have shape (T >= 2, J, 3); got {joints.shape}")
    return joints
