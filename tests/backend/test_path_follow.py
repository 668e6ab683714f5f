"""Locomotion warped onto a ground path: synthetic straight walks put on lines, a circle and an S
curve; and the generation around it (a stand-in engine that walks)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from backend.motion import foot_lock as locking
from backend.motion.features import bone_lengths
from backend.motion.path_follow import (
    facing_error,
    follow_path,
    ground_path,
    locomotion_speed,
    nearest_on_path,
    path_deviation,
    path_length,
    seconds_for_path,
    tangent_heading,
    travel,
    travelled_distance,
    warp_to_path,
)
from backend.motion.plausibility import planted_foot_sliding
from backend.motion.skeleton import T2M
from tests.backend.gait_helpers import stand, walk

FPS = 20.0


@pytest.fixture(scope="module")
def straight():
    return walk(num_frames=400)  # ~0.85 m/s along +Z, its stance feet planted exactly


def circle(radius: float = 3.0, points: int = 721) -> np.ndarray:
    """Starting at the origin heading +Z, turning toward +X (clockwise seen from above)."""
    angle = np.linspace(0.0, 2 * np.pi, points)
    return np.stack([radius - radius * np.cos(angle), radius * np.sin(angle)], axis=-1)


def s_curve() -> np.ndarray:
    z = np.linspace(0.0, 12.0, 481)
    return np.stack([1.5 * np.sin(2 * np.pi * z / 12.0), z], axis=-1)


def test_a_straight_walk_on_its_own_line_is_unchanged(straight):
    warp = warp_to_path(straight.joints, [[0.0, 0.0], [0.0, 40.0]])
    np.testing.assert_allclose(warp.joints, straight.joints, atol=1e-9)
    assert not warp.reached_end and warp.frames == 400
    assert warp.travelled == pytest.approx(travelled_distance(straight.joints))


def test_on_another_line_the_walk_is_moved_and_turned_rigidly(straight):
    # from (5, 2) toward -X: a quarter turn to the right (yaw -90 degrees)
    warp = warp_to_path(straight.joints, np.array([[5.0, 0.0, 2.0], [-40.0, 7.0, 2.0]]))  # (N, 3): Y ignored
    source = straight.joints
    expected = source.copy()
    expected[..., 0], expected[..., 2] = 5.0 - source[..., 2], 2.0 + source[..., 0]
    np.testing.assert_allclose(warp.joints, expected, atol=1e-9)
    np.testing.assert_allclose(warp.rotation, -np.pi / 2)


@pytest.mark.parametrize("path", [circle(), s_curve()], ids=["circle r=3 m", "S curve"])
def test_a_walk_follows_a_curve_and_the_lock_removes_the_sliding_the_warp_adds(straight, path):
    followed = follow_path(straight.joints, straight.contacts, path)
    joints = followed.joints.astype(np.float64)
    assert path_deviation(joints, path) < 0.03
    assert facing_error(joints, path) < 3.0
    assert followed.warp.frames == len(joints)
    # turning a planted foot with the body slides it; the lock on the original plants takes it out again
    planted = locking.planted_contacts(straight.joints, straight.contacts, FPS)
    unwarped = locking.foot_lock(straight.joints, planted).joints[: len(joints)]
    assert planted_foot_sliding(followed.warp.joints, FPS) > 0.02
    assert planted_foot_sliding(joints, FPS) <= 1.2 * planted_foot_sliding(unwarped, FPS) + 0.005
    np.testing.assert_array_equal(followed.planted, planted[: len(joints)])
    # the skeleton's bones, and no joint below the floor that was not already
    lengths = bone_lengths(joints)[:, 1:]
    np.testing.assert_allclose(lengths, np.broadcast_to(np.asarray(T2M.bone_lengths)[1:], lengths.shape), atol=1e-4)
    assert joints[..., 1].min() >= min(0.0, straight.joints[..., 1].min()) - 1e-3


def test_the_motion_stops_where_the_path_ends(straight):
    path = circle()[:181]  # a quarter circle: 4.7 m
    warp = warp_to_path(straight.joints, path)
    assert warp.reached_end and warp.frames < 400
    assert warp.travelled == pytest.approx(path_length(path), abs=0.05)
    end = np.asarray(path[-1])
    assert np.linalg.norm(warp.joints[-1, 0, [0, 2]] - end) < 0.1
    unlocked = follow_path(straight.joints, straight.contacts, path, foot_lock=False)
    assert unlocked.lock is None and len(unlocked.joints) == warp.frames


def test_path_geometry():
    corner = np.array([[0.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    assert path_length(corner) == pytest.approx(4.0)
    distance, arc = nearest_on_path(corner, np.array([[0.5, 1.0], [1.0, 3.0], [-1.0, -1.0]]))
    np.testing.assert_allclose(distance, [0.5, 1.0, np.sqrt(2)])
    np.testing.assert_allclose(arc, [1.0, 3.0, 0.0])
    # a corner turns the tangent over +-corner_m of arc, not in one step
    headings = np.degrees(tangent_heading(corner, np.array([0.5, 1.9, 2.0, 2.1, 3.5]), corner_m=0.3))
    np.testing.assert_allclose(headings[[0, 2, 4]], [0.0, 45.0, 90.0], atol=1e-9)
    assert 0.0 < headings[1] < 45.0 < headings[3] < 90.0
    # repeated points are dropped
    assert len(ground_path([[0, 0], [0, 0], [1, 0]])) == 2


def test_travel_speed_and_seconds(straight):
    assert locomotion_speed(straight.joints) == pytest.approx(0.85, abs=0.05)
    heading = travel(straight.joints).heading
    np.testing.assert_allclose(heading, 0.0, atol=1e-6)  # a walk along +Z
    assert seconds_for_path(10.0, 1.0) == pytest.approx((10.0 + 1.0) * 1.15)
    with pytest.raises(ValueError, match="speed must be a positive number"):
        seconds_for_path(10.0, 0.0)


def test_bad_input_is_refused_naming_the_problem(straight):
    with pytest.raises(ValueError, match=r"path must have shape \(N, 2\)"):
        warp_to_path(straight.joints, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="at least 2 distinct points"):
        warp_to_path(straight.joints, [[1.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="path contains NaN"):
        path_length([[0.0, 0.0], [np.nan, 1.0]])
    with pytest.raises(ValueError, match="the motion does not travel"):
        warp_to_path(stand(40), [[0.0, 0.0], [0.0, 5.0]])
    assert travelled_distance(stand(40)) == 0.0
    with pytest.raises(ValueError, match=r"expected shape \(T, 22, 3\)"):
        warp_to_path(np.zeros((10, 21, 3)), [[0.0, 0.0], [0.0, 5.0]])
    with pytest.raises(ValueError, match="fps must be a positive number"):
        warp_to_path(straight.joints, [[0.0, 0.0], [0.0, 5.0]], fps=-1)


# -- the generation around it -------------------------------------------------------------------------
class WalkingEngine:
    """Stands in for backend.service.engine.Engine where backend.sequence and backend.follow_path call it:
    every clip is the synthetic walk (the continuation placed on the motion so far by the sequence)."""

    def __init__(self):
        self.bundle = SimpleNamespace(fps=FPS, skeleton="t2m")
        self.max_frames = 196
        self.calls = []

    @staticmethod
    def _result(joints):
        return SimpleNamespace(samples=[SimpleNamespace(joints=joints.astype(np.float32))])

    def generate(self, texts, seconds=None, frames=None, seed=0, **_):
        frames = frames if frames is not None else int(round(seconds * FPS / 4)) * 4
        self.calls.append(("generate", texts[0], frames, seed))
        return [self._result(walk(num_frames=frames).joints)]

    def inpaint(self, text, joints, keep, frames=None, seed=0, **_):
        self.calls.append(("inpaint", text, frames, seed))
        return self._result(walk(num_frames=frames).joints)


def test_path_generation_probes_the_speed_and_generates_enough_locomotion():
    from backend.follow_path import generate_path_follow

    engine = WalkingEngine()
    seen = []
    result = generate_path_follow(engine, "a person walks", s_curve(), seed=4, progress=lambda *a: seen.append(a))
    assert result.speed == pytest.approx(0.85, abs=0.05)
    assert result.seconds == pytest.approx(seconds_for_path(path_length(s_curve()), result.speed))
    assert result.reached_end and len(result.joints) == result.warp.frames <= len(result.source)
    assert path_deviation(result.joints, s_curve()) < 0.1
    assert engine.calls[0] == ("generate", "a person walks", 120, 4)  # the 6 s probe, the request's seed
    assert seen[0] == (1, len(seen)) and seen[-1] == (len(seen), len(seen)) and len(seen) >= 3


def test_path_generation_refuses_what_does_not_travel_or_is_too_long():
    from backend.follow_path import generate_path_follow
    from backend.sequence import SequenceCancelled

    class StandingEngine(WalkingEngine):
        def generate(self, texts, seconds=None, frames=None, seed=0, **_):
            return [self._result(stand(int(round((seconds or frames / FPS) * FPS))))]

    with pytest.raises(ValueError, match="travels at 0.00 m/s"):
        generate_path_follow(StandingEngine(), "a person waves", s_curve())
    with pytest.raises(ValueError, match="more than the 300 s"):
        generate_path_follow(WalkingEngine(), "a person walks", [[0.0, 0.0], [0.0, 400.0]])
    with pytest.raises(SequenceCancelled, match="before the speed probe"):
        generate_path_follow(WalkingEngine(), "a person walks", s_curve(), cancelled=lambda: True)
