"""Physics and sanity of the corpus motion synthesis, measured with the generator's own
planted-foot intervals over a few hundred seeded sequences covering every family."""

from __future__ import annotations

import numpy as np
import pytest

from backend.motion.skeleton import get_skeleton
from training.corpus.actions import (
    FAMILIES,
    LOCOMOTION_FAMILIES,
    MAX_SECONDS,
    MIN_SECONDS,
    Action,
    Sequence,
    param_space,
    sample_action,
    sample_sequence,
    synthesize,
)
from training.corpus.synthesis import sole_offsets

SINGLES_PER_FAMILY = 8
COMPOSITIONS = 120


def _corpus(skeleton: str, seed: int):
    rng = np.random.default_rng(seed)
    sequences = [Sequence((sample_action(rng, f),)) for f in FAMILIES for _ in range(SINGLES_PER_FAMILY)]
    sequences += [sample_sequence(rng, num_actions=int(rng.integers(2, 4))) for _ in range(COMPOSITIONS)]
    return [synthesize(s, rng, skeleton) for s in sequences]


@pytest.fixture(scope="module", params=["t2m", "kit"])
def corpus(request):
    return request.param, _corpus(request.param, seed=1234)


def _metres(skeleton: str) -> float:
    """Multiply metres by this to get the skeleton's unit."""
    return get_skeleton(skeleton).unit_scale


def test_bone_lengths_match_the_skeleton(corpus):
    name, motions = corpus
    sk = get_skeleton(name)
    parents = np.array(sk.parents)
    expected = np.asarray(sk.bone_lengths)[1:]
    worst = 0.0
    for m in motions:
        bones = np.linalg.norm(m.joints[:, 1:] - m.joints[:, parents[1:]], axis=-1)
        worst = max(worst, float(np.abs(bones - expected).max()))
    assert worst < 0.001 * _metres(name), f"bone length off by {worst} {sk.unit}"


def test_feet_never_below_the_floor(corpus):
    name, motions = corpus
    soles = sole_offsets(name)
    lowest = np.inf
    for m in motions:
        for side in ("left", "right"):
            for joint, offset in soles[side].items():
                lowest = min(lowest, float((m.joints[:, joint, 1] - offset).min()))
    assert lowest > -0.01 * _metres(name), f"a sole reaches {lowest} below the floor"


def test_planted_feet_do_not_slide(corpus):
    name, motions = corpus
    soles = sole_offsets(name)
    worst = 0.0
    for m in motions:
        t = m.joints.shape[0]
        for side in ("left", "right"):
            intervals = m.contacts[side]
            assert intervals, "every clip has planted feet"
            for (s0, e0), (s1, _) in zip(intervals[:-1], intervals[1:]):
                assert e0 < s1, f"contact intervals overlap or touch: {intervals}"
            for s, e in intervals:
                assert 0 <= s < e <= t
                for joint in soles[side]:
                    drift = np.linalg.norm(m.joints[s:e, joint] - m.joints[s, joint], axis=-1).max()
                    worst = max(worst, float(drift))
    assert worst <= 0.02 * _metres(name), f"a planted foot slides {worst}"


def test_planted_feet_stand_on_the_floor(corpus):
    name, motions = corpus
    soles = sole_offsets(name)
    for m in motions:
        for side in ("left", "right"):
            ankle = min(soles[side])
            for s, e in m.contacts[side]:
                height = m.joints[s, ankle, 1] - soles[side][ankle]
                assert abs(height) < 0.01 * _metres(name), f"planted {side} ankle floats at {height}"


def test_clip_lengths_within_bounds(corpus):
    name, motions = corpus
    sk = get_skeleton(name)
    for m in motions:
        t = m.joints.shape[0] - 1  # feature frames: the data sets' length limits are on these
        assert sk.min_frames <= t <= sk.max_frames
        assert MIN_SECONDS - 1e-9 <= t / m.fps <= MAX_SECONDS + 1e-9
        assert m.fps == sk.fps
        assert m.joints.shape[1:] == (sk.num_joints, 3) and m.joints.dtype == np.float64
        assert np.isfinite(m.joints).all()


def test_segments_tile_the_clip_in_order(corpus):
    _, motions = corpus
    for m in motions:
        assert [s[0] for s in m.segments] == list(range(len(m.sequence.actions)))
        assert m.segments[0][1] == 0 and m.segments[-1][2] == m.joints.shape[0]
        for a, b in zip(m.segments[:-1], m.segments[1:]):
            assert a[2] == b[1] and a[1] < a[2]


@pytest.mark.parametrize("skeleton", ["t2m", "kit"])
def test_deterministic_for_a_seed(skeleton):
    def make(seed):
        rng = np.random.default_rng(seed)
        return [synthesize(sample_sequence(rng), rng, skeleton) for _ in range(5)]

    a, b, c = make(7), make(7), make(8)
    for x, y in zip(a, b):
        assert x.key() == y.key() and x.contacts == y.contacts
        np.testing.assert_array_equal(x.joints, y.joints)
    assert any(x.joints.shape != z.joints.shape or not np.allclose(x.joints, z.joints) for x, z in zip(a, c))


def test_same_action_twice_differs():
    action = Action("walk", {"direction": "forward", "steps": 6, "speed": "normal"})
    rng = np.random.default_rng(0)
    first, second = (synthesize(Sequence((action,)), rng) for _ in range(2))
    assert first.joints.shape != second.joints.shape or np.abs(first.joints - second.joints).max() > 0.02


def test_sampling_produces_every_family_and_composition_length():
    rng = np.random.default_rng(0)
    seen, lengths = set(), set()
    for _ in range(600):
        s = sample_sequence(rng)
        seen.update(s.families)
        lengths.add(len(s.actions))
        assert all(a != b for a, b in zip(s.families[:-1], s.families[1:]))
    assert seen == set(FAMILIES)
    assert lengths == {1, 2, 3}


def test_restricted_space_is_respected():
    space = param_space()
    space["turn"]["angle"] = (90,)
    space["clap"]["count"] = (2, 4)
    rng = np.random.default_rng(3)
    for _ in range(300):
        for a in sample_sequence(rng, space=space).actions:
            if a.family == "turn":
                assert a["angle"] == 90
            if a.family == "clap":
                assert a["count"] in (2, 4)


def test_key_round_trips_and_is_json():
    import json

    rng = np.random.default_rng(5)
    m = synthesize(sample_sequence(rng, num_actions=3), rng)
    record = json.loads(json.dumps(m.key()))
    assert Sequence.from_key(record["actions"]) == m.sequence
    assert record["frames"] == m.joints.shape[0]


def test_a_slightly_long_sequence_is_compressed_and_a_far_too_long_one_rejected():
    sk = get_skeleton("t2m")
    long = Sequence(
        (Action("walk", {"direction": "forward", "steps": 12, "speed": "slow"}), Action("clap", {"count": 3}))
    )  # about 11 s: sample_sequence never draws it
    m = synthesize(long, np.random.default_rng(0))
    assert m.joints.shape[0] - 1 == sk.max_frames
    soles = sole_offsets("t2m")
    for side in ("left", "right"):
        for s, e in m.contacts[side]:
            for joint in soles[side]:
                assert np.linalg.norm(m.joints[s:e, joint] - m.joints[s, joint], axis=-1).max() < 1e-9
    far_too_long = Sequence(
        (
            Action("walk", {"direction": "forward", "steps": 12, "speed": "slow"}),
            Action("sit", {"hold": 2.0}),
            Action("stand", {"duration": 4.0}),
        )
    )
    with pytest.raises(ValueError, match="fits"):
        synthesize(far_too_long, np.random.default_rng(0))


def test_invalid_actions_are_rejected():
    with pytest.raises(ValueError, match="circle"):
        Action("walk", {"direction": "clockwise", "steps": 3, "speed": "slow"})
    with pytest.raises(ValueError, match="angle"):
        Action("turn", {"direction": "left", "angle": 45})
    with pytest.raises(ValueError, match="family"):
        Action("moonwalk", {})


# ---- per-family sanity: measurements that a broken generator would fail --------------------


def _one(action: Action, seed: int = 0, skeleton: str = "t2m"):
    m = synthesize(Sequence((action,)), np.random.default_rng(seed), skeleton)
    return m, m.joints / _metres(skeleton)


def _facing_deg(joints: np.ndarray, skeleton: str = "t2m") -> np.ndarray:
    """(T,) facing yaw in degrees from the skeleton's face joints, as HumanML3D computes it."""
    r_hip, l_hip, r_sh, l_sh = get_skeleton(skeleton).face_joints
    across = joints[:, r_hip] - joints[:, l_hip] + joints[:, r_sh] - joints[:, l_sh]
    forward = np.cross([0.0, 1.0, 0.0], across)
    return np.degrees(np.unwrap(np.arctan2(forward[:, 0], forward[:, 2])))


def _rising_edges(mask: np.ndarray) -> int:
    return int(np.sum(np.diff(mask.astype(int)) == 1) + (1 if mask[0] else 0))


@pytest.mark.parametrize("family", LOCOMOTION_FAMILIES)
@pytest.mark.parametrize(
    "direction,axis,sign", [("forward", 2, 1), ("backward", 2, -1), ("left", 0, 1), ("right", 0, -1)]
)
def test_straight_locomotion_travels_the_named_way(family, direction, axis, sign):
    for seed in range(3):
        m, j = _one(Action(family, {"direction": direction, "steps": 6, "speed": "normal"}), seed)
        travel = j[-1, 0] - j[0, 0]
        assert sign * travel[axis] > 0.6, travel
        assert abs(travel[2 - axis]) < 0.15 * abs(travel[axis]), travel
        facing = _facing_deg(j)
        assert np.abs(facing).max() < 20.0, "straight gaits keep facing +Z"


@pytest.mark.parametrize("family", LOCOMOTION_FAMILIES)
def test_step_count_matches_foot_landings(family):
    for steps in (2, 5, 8):
        m, _ = _one(Action(family, {"direction": "forward", "steps": steps, "speed": "normal"}), steps)
        landings = sum(len(m.contacts[side]) - 1 for side in ("left", "right"))
        assert landings == steps


@pytest.mark.parametrize("family", ["walk", "run"])
def test_running_has_flight_and_walking_does_not(family):
    soles = sole_offsets("t2m")
    m, j = _one(Action(family, {"direction": "forward", "steps": 8, "speed": "normal"}), 1)
    # each foot's lowest sole point (over its ankle and toe joints) above the floor
    lowest = np.stack(
        [np.min([j[:, k, 1] - off for k, off in soles[side].items()], 0) for side in ("left", "right")], 1
    )
    airborne = (lowest > 0.03).all(1)
    if family == "run":
        assert airborne.sum() >= 4
    else:
        assert (lowest.min(1) < 0.015).all(), "a walk always keeps a foot on the ground"


@pytest.mark.parametrize("direction,turn_sign", [("clockwise", -1), ("counterclockwise", 1)])
def test_circles_come_round(direction, turn_sign):
    m, j = _one(Action("walk", {"direction": direction, "steps": 12, "speed": "normal"}), 2)
    facing = _facing_deg(j)
    assert turn_sign * (facing[-1] - facing[0]) == pytest.approx(360.0, abs=30.0)
    path = np.linalg.norm(np.diff(j[:, 0, [0, 2]], axis=0), axis=1).sum()
    assert path > 3.0
    assert np.linalg.norm(j[-1, 0, [0, 2]] - j[0, 0, [0, 2]]) < 0.25 * path


@pytest.mark.parametrize("skeleton", ["t2m", "kit"])
@pytest.mark.parametrize(
    "direction,angle,expected", [("left", 90, 90), ("right", 90, -90), ("left", 180, 180), ("right", 180, -180)]
)
def test_turns_end_rotated_by_the_angle(skeleton, direction, angle, expected):
    for seed in range(3):
        m, j = _one(Action("turn", {"direction": direction, "angle": angle}), seed, skeleton)
        facing = _facing_deg(j, skeleton)
        assert facing[-1] - facing[0] == pytest.approx(expected, abs=15.0)
        assert np.linalg.norm(j[-1, 0, [0, 2]] - j[0, 0, [0, 2]]) < 0.3


@pytest.mark.parametrize("skeleton", ["t2m", "kit"])
def test_walk_forward_faces_and_travels_plus_z(skeleton):
    m, j = _one(Action("walk", {"direction": "forward", "steps": 6, "speed": "fast"}), 4, skeleton)
    assert abs(_facing_deg(j, skeleton)).max() < 20.0
    assert j[-1, 0, 2] - j[0, 0, 2] > 1.5


def test_composition_turn_then_walk_goes_left():
    sequence = Sequence(
        (
            Action("turn", {"direction": "left", "angle": 90}),
            Action("walk", {"direction": "forward", "steps": 6, "speed": "normal"}),
        )
    )
    m = synthesize(sequence, np.random.default_rng(0))
    travel = m.joints[-1, 0] - m.joints[0, 0]
    assert travel[0] > 1.5 and abs(travel[2]) < 0.5  # +X is the character's left


@pytest.mark.parametrize("direction", ["in_place", "forward"])
@pytest.mark.parametrize("count", [1, 2, 3, 4])
def test_jumps_leave_the_ground_count_times(direction, count):
    soles = sole_offsets("t2m")
    for seed in range(2):
        m, j = _one(Action("jump", {"direction": direction, "count": count}), seed)
        left = j[:, 7, 1] - soles["left"][7]
        right = j[:, 8, 1] - soles["right"][8]
        airborne = (left > 0.03) & (right > 0.03)
        assert _rising_edges(airborne) == count
        travel = j[-1, 0, 2] - j[0, 0, 2]
        if direction == "forward":
            assert travel > 0.3 * count
        else:
            assert abs(travel) < 0.15


def _above_shoulder(j, side):
    wrist, shoulder = (20, 16) if side == "left" else (21, 17)
    return j[:, wrist, 1] - j[:, shoulder, 1]


@pytest.mark.parametrize("side", ["left", "right", "both"])
def test_wave_raises_the_named_hand_and_oscillates(side):
    count = 4
    m, j = _one(Action("wave", {"side": side, "count": count}), 3)
    for s in ("left", "right"):
        up = _above_shoulder(j, s)
        if side in (s, "both"):
            assert (up > 0.1).mean() > 0.3
            wrist, elbow = (20, 18) if s == "left" else (21, 19)
            lateral = (j[:, wrist, 0] - j[:, elbow, 0])[up > 0.1]
            turns = np.sum(np.diff(np.sign(np.diff(lateral))) != 0)
            assert turns >= 2 * count - 2
        else:
            assert up.max() < 0.0


@pytest.mark.parametrize("side", ["left", "right", "both"])
def test_raise_puts_the_named_wrist_above_its_shoulder(side):
    m, j = _one(Action("raise_arms", {"side": side, "hold": 1.0}), 1)
    for s in ("left", "right"):
        up = _above_shoulder(j, s)
        if side in (s, "both"):
            assert up.max() > 0.3
        else:
            assert up.max() < 0.0


@pytest.mark.parametrize("count", [1, 3, 6])
def test_clap_brings_the_wrists_together_count_times(count):
    m, j = _one(Action("clap", {"count": count}), count)
    distance = np.linalg.norm(j[:, 20] - j[:, 21], axis=-1)
    assert _rising_edges(distance < 0.12) == count
    assert distance.max() > 0.3


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("count", [1, 3])
def test_punch_extends_the_named_arm_count_times(side, count):
    m, j = _one(Action("punch", {"side": side, "count": count}), 2)
    reach = {s: j[:, w, 2] - j[:, sh, 2] for s, w, sh in (("left", 20, 16), ("right", 21, 17))}
    other = "right" if side == "left" else "left"
    assert _rising_edges(reach[side] > 0.4) == count
    assert reach[other].max() < 0.35


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("count", [1, 2])
def test_kick_lifts_the_named_foot_above_the_other(side, count):
    m, j = _one(Action("kick", {"side": side, "count": count}), 5)
    kicker, standing = (7, 8) if side == "left" else (8, 7)
    lift = j[:, kicker, 1] - j[:, standing, 1]
    assert _rising_edges(lift > 0.3) == count
    assert (j[:, kicker, 2] - j[:, standing, 2]).max() > 0.3  # forward, not backward
    assert len(m.contacts["left" if standing == 7 else "right"]) == 1


@pytest.mark.parametrize("style", ["squat", "crouch"])
@pytest.mark.parametrize("count", [1, 3])
def test_squat_lowers_the_pelvis_count_times_on_planted_feet(style, count):
    m, j = _one(Action("squat", {"style": style, "count": count}), 0)
    drop = j[0, 0, 1] - j[:, 0, 1]
    assert _rising_edges(drop > 0.25) == count
    assert m.contacts["left"] == [(0, j.shape[0])] and m.contacts["right"] == [(0, j.shape[0])]
    assert abs(j[-1, 0, 1] - j[0, 0, 1]) < 0.05


def test_sit_reaches_the_floor_and_stands_up():
    m, j = _one(Action("sit", {"hold": 1.0}), 0)
    assert j[:, 0, 1].min() < 0.3
    assert j[-1, 0, 1] > 0.8 and j[0, 0, 1] > 0.8


@pytest.mark.parametrize("depth,minimum", [("slight", 15.0), ("deep", 35.0)])
def test_bow_flexes_the_spine(depth, minimum):
    m, j = _one(Action("bow", {"depth": depth, "count": 1}), 0)
    trunk = j[:, 12] - j[:, 0]
    tilt = np.degrees(np.arccos(trunk[:, 1] / np.linalg.norm(trunk, axis=-1)))
    assert tilt.max() - tilt[0] > minimum
    assert j[:, 15, 2].max() - j[0, 15, 2] > 0.1  # the head goes forward


@pytest.mark.parametrize("first,sign", [("left", 1), ("right", -1)])
def test_look_around_turns_the_upper_body_first_way_then_the_other(first, sign):
    m, j = _one(Action("look_around", {"first": first}), 0)
    shoulders = j[:, 17] - j[:, 16]  # left to right shoulder... right minus left
    chest_yaw = np.degrees(
        np.arctan2(np.cross([0.0, 1.0, 0.0], shoulders)[:, 0], np.cross([0.0, 1.0, 0.0], shoulders)[:, 2])
    )
    first_peak = np.argmax(sign * chest_yaw)
    second_peak = np.argmax(-sign * chest_yaw)
    assert sign * chest_yaw[first_peak] > 8.0 and -sign * chest_yaw[second_peak] > 8.0
    assert first_peak < second_peak
    head = j[:, 15] - j[:, 12]
    head_yaw = np.degrees(np.arctan2(head[:, 0], head[:, 2]))
    assert np.ptp(head_yaw) > 60.0


def test_stretch_puts_both_wrists_over_the_head():
    m, j = _one(Action("stretch", {"hold": 1.0}), 0)
    assert (j[:, 20, 1] - j[:, 15, 1]).max() > 0.2 and (j[:, 21, 1] - j[:, 15, 1]).max() > 0.2


def test_stand_stays_in_place_on_planted_feet():
    m, j = _one(Action("stand", {"duration": 3.0}), 0)
    assert np.linalg.norm(j[:, 0, [0, 2]] - j[0, 0, [0, 2]], axis=-1).max() < 0.1
    assert m.contacts == {"left": [(0, j.shape[0])], "right": [(0, j.shape[0])]}
    assert np.abs(_facing_deg(j)).max() < 10.0
