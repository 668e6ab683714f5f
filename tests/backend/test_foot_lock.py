"""Pinning planted feet (backend.motion.foot_lock) on synthetic walks with sliding feet, which frames
count as planted (planted_contacts), and in-painting's kept frames."""

from __future__ import annotations

import numpy as np
import pytest

from backend.motion.features import bone_lengths
from backend.motion.foot_lock import (
    LEG_JOINTS,
    LEGS,
    PLANTED_HEIGHT,
    PLANTED_SPEED,
    foot_lock,
    knee_bend,
    planted_contacts,
    planted_mask,
    planted_speed,
    runs,
)
from backend.motion.skeleton import T2M
from backend.motion.skeleton_fit import bend_direction, fit_to_skeleton
from backend.motion.synthetic import random_motion
from tests.backend.gait_helpers import FOOT_HEIGHT, slide, stand, stretch, walk

TARGET = np.asarray(T2M.bone_lengths)
CARRIED = [j for j in range(T2M.num_joints) if j not in LEG_JOINTS]


def _sliding_walk(seed: int, heading: float = 0.0):
    """(walk, fitted joints, lock result): a walk whose planted feet skate at 0.2 m/s, bones stretched
    by smooth noise (5% std), fitted onto the skeleton, then locked."""
    w = walk(heading=heading)
    fitted = fit_to_skeleton(stretch(slide(w.joints, w.stance, speed=0.2), spread=0.05, seed=seed)).joints
    return w, fitted, foot_lock(fitted, w.contacts)


def _below_floor(locked: np.ndarray, given: np.ndarray) -> float:
    """metres the lock took any joint below min(0, its input height) (<= 0 when nothing sank)."""
    return float((np.minimum(given[..., 1], 0.0) - locked[..., 1]).max())


@pytest.mark.parametrize("seed, heading", [(0, 0.0), (1, 1.2), (2, -2.5)])
def test_planted_feet_hold_and_stop_sliding(seed, heading):
    w, fitted, lock = _sliding_walk(seed, heading)
    assert lock.locked_frames == tuple(int(n) for n in w.stance.sum(axis=0))
    assert lock.max_drift < 0.01
    before, after = planted_speed(fitted, w.stance), planted_speed(lock.joints, w.stance)
    assert before > 0.15  # the premise: the feet slide
    assert after * 3 <= before
    # every anchor is where its run began, and the planted ankle and toe stay on it
    for f, (ankle, toe) in enumerate(((7, 10), (8, 11))):
        for first, last in runs(w.stance[:, f]):
            held = lock.joints[first : last + 1][:, [ankle, toe]]
            assert np.abs(held - fitted[first, [ankle, toe]]).max() < 0.01


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_lock_keeps_bone_lengths_and_sinks_nothing(seed):
    _, fitted, lock = _sliding_walk(seed)
    assert np.abs(bone_lengths(lock.joints)[:, 1:] - TARGET[1:]).max() < 1e-6
    assert _below_floor(lock.joints, fitted) < 1e-3
    assert lock.reverted_frames == 0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_knees_never_flip_and_stay_continuous(seed):
    _, fitted, lock = _sliding_walk(seed)
    given, locked = knee_bend(fitted), knee_bend(lock.joints)
    # a flip puts the knee on the other side: the signed bend changes sign
    assert np.all(locked * given > -1e-9)
    step_given, step_locked = np.abs(np.diff(given, axis=0)), np.abs(np.diff(locked, axis=0))
    # no faster than the input's fastest knee, per leg, plus 0.1 rad
    assert np.all(step_locked.max(axis=0) <= step_given.max(axis=0) + 0.1)
    # and frame by frame within the input's change plus 0.5 rad: a pinned stance leg must change its
    # bend where the input slid the foot along with the hip (its knee barely moved), and near full
    # extension a centimetre of reach is a quarter radian of bend; a flip of a bent knee is a full turn
    assert np.all(step_locked <= step_given + 0.5)


def test_blending_in_and_out_makes_no_jump():
    for seed in range(3):
        _, fitted, lock = _sliding_walk(seed)
        step_given = np.linalg.norm(np.diff(fitted, axis=0), axis=-1).max(axis=0)
        step_locked = np.linalg.norm(np.diff(lock.joints, axis=0), axis=-1).max(axis=0)
        assert np.all(step_locked <= step_given + 0.05)


def test_no_contacts_no_change():
    joints = walk().joints
    lock = foot_lock(joints, np.zeros((len(joints) - 1, 4)))
    assert np.array_equal(lock.joints, joints)
    assert lock.locked_frames == (0, 0) and lock.max_drift == 0 and lock.pelvis_lowered_frames == 0


def test_frames_away_from_every_contact_are_untouched():
    w, fitted, lock = _sliding_walk(0)
    blend = 3
    for f, legs in enumerate(((4, 7, 10), (5, 8, 11))):
        near = np.zeros(len(fitted), bool)
        for first, last in runs(w.stance[:, f]):
            near[max(first - blend, 0) : last + blend + 1] = True
        still = ~near & (lock.joints[:, 0, 1] == fitted[:, 0, 1])
        assert still.sum() > 5
        assert np.array_equal(lock.joints[still][:, list(legs)], fitted[still][:, list(legs)])
    assert np.array_equal(lock.joints[:, CARRIED, 0::2], fitted[:, CARRIED, 0::2])  # only ever moved down


def test_contacts_of_t_minus_1_rows_repeat_their_last_row():
    w = walk()
    padded = np.concatenate([w.contacts, w.contacts[-1:]], axis=0)
    a, b = foot_lock(w.joints, w.contacts), foot_lock(w.joints, padded)
    assert np.array_equal(a.joints, b.joints)
    mask = planted_mask(np.array([[0.6, 0.0, 0.0, 0.2], [0.0, 0.9, 0.5, 0.0]]), 3)
    assert mask.tolist() == [[True, False], [True, False], [True, False]]  # ankle OR toe; > 0.5 strictly


def test_pelvis_goes_down_just_enough_and_carries_the_upper_body():
    rise = 0.06 * np.sin(np.linspace(0, np.pi, 40))  # the body floats up 6 cm, the feet "planted"
    joints = stand(rise=rise)
    lock = foot_lock(joints, np.ones((39, 4)))
    assert lock.max_drift < 1e-9
    assert lock.pelvis_lowered_frames > 20
    drop = joints[:, 0, 1] - lock.joints[:, 0, 1]
    # the upper body moves with the pelvis, straight down
    assert np.allclose(joints[:, CARRIED] - lock.joints[:, CARRIED], drop[:, None, None] * [0, 1, 0], atol=1e-12)
    # just enough: at the top the leg that needs the most is straight (full reach), not bent deeper
    top = int(np.argmax(rise))
    slack = [
        TARGET[k] + TARGET[a] - np.linalg.norm(lock.joints[top, a] - lock.joints[top, h])
        for h, k, a in ((1, 4, 7), (2, 5, 8))
    ]
    assert min(slack) == pytest.approx(0.0, abs=1e-9) and max(slack) < 0.01
    assert 0 < lock.max_pelvis_drop < 0.06
    # smoothly: the drop changes by under a centimetre a frame
    assert np.abs(np.diff(drop)).max() < 0.01
    assert np.abs(bone_lengths(lock.joints)[:, 1:] - TARGET[1:]).max() < 1e-6


def test_max_drop_caps_the_pelvis_and_the_foot_falls_short():
    rise = 0.15 * np.sin(np.linspace(0, np.pi, 40))
    joints = stand(rise=rise)
    lock = foot_lock(joints, np.ones((39, 4)), max_drop=0.03)
    assert lock.max_pelvis_drop == pytest.approx(0.03)
    assert lock.max_drift > 0.05  # reported, not hidden
    top = int(np.argmax(rise))
    hip, ankle, anchor = lock.joints[top, 1], lock.joints[top, 7], joints[0, 7]
    reach = TARGET[4] + TARGET[7]
    assert np.linalg.norm(ankle - hip) == pytest.approx(reach, abs=1e-9)
    toward = (anchor - hip) / np.linalg.norm(anchor - hip)
    assert np.abs((ankle - hip) - reach * toward).max() < 1e-9


def test_the_pelvis_never_takes_a_hand_below_the_floor():
    rise = 0.06 * np.sin(np.linspace(0, np.pi, 40))
    joints = stand(rise=rise)
    joints[:, 20, 1] = 0.01  # a hand 1 cm above the floor (bones no longer matter for the carried joints)
    lock = foot_lock(joints, np.ones((39, 4)), bone_lengths=TARGET)
    assert lock.joints[:, 20, 1].min() >= -1e-12
    assert lock.max_pelvis_drop <= 0.01 + 1e-12


def test_an_anchor_below_the_floor_is_lifted_onto_it():
    w = walk()
    joints = w.joints - np.array([0.0, 0.06, 0.0])  # the planted feet 2 cm under the floor
    lock = foot_lock(joints, w.contacts)
    for f, (ankle, toe) in enumerate(((7, 10), (8, 11))):
        for first, last in runs(w.stance[:, f]):
            assert lock.joints[first : last + 1][:, [ankle, toe], 1].min() >= -1e-9
    assert _below_floor(lock.joints, joints) < 1e-3


@pytest.mark.parametrize("blend_frames", [0, 1, 6])
def test_any_blend_length_holds_the_feet(blend_frames):
    w = walk()
    fitted = fit_to_skeleton(stretch(slide(w.joints, w.stance), seed=5)).joints
    lock = foot_lock(fitted, w.contacts, blend_frames=blend_frames)
    assert lock.max_drift < 0.01
    assert planted_speed(lock.joints, w.stance) * 3 <= planted_speed(fitted, w.stance)
    assert np.abs(bone_lengths(lock.joints)[:, 1:] - TARGET[1:]).max() < 1e-6
    assert _below_floor(lock.joints, fitted) < 1e-3


def test_runs_and_planted_speed():
    assert runs(np.array([1, 1, 0, 0, 1, 0, 1], bool)) == [(0, 1), (4, 4), (6, 6)]
    assert runs(np.zeros(4, bool)) == []
    joints = np.zeros((3, 22, 3))
    joints[:, 7, 0] = [0.0, 0.05, 0.10]  # the left ankle moves 5 cm a frame: 1 m/s
    planted = np.array([[True, False]] * 3)
    assert planted_speed(joints, planted) == pytest.approx(0.5)  # the ankle's 1 m/s and the toe's 0
    assert np.isnan(planted_speed(joints, np.zeros((3, 2), bool)))


def test_bad_arguments_are_refused():
    joints = walk(num_frames=20).joints
    with pytest.raises(ValueError, match="contacts"):
        foot_lock(joints, np.zeros((18, 4)))
    with pytest.raises(ValueError, match="contacts"):
        foot_lock(joints, np.zeros((19, 2)))
    with pytest.raises(ValueError, match="blend_frames"):
        foot_lock(joints, np.zeros((19, 4)), blend_frames=-1)
    with pytest.raises(ValueError, match="max_drop"):
        foot_lock(joints, np.zeros((19, 4)), max_drop=-0.1)
    with pytest.raises(ValueError, match="bone_lengths"):
        foot_lock(joints, np.zeros((19, 4)), bone_lengths=np.ones(3))
    with pytest.raises(ValueError, match="shape"):
        foot_lock(joints[:, :10], np.zeros((19, 4)))


@pytest.mark.parametrize("seed", range(12))
def test_random_motions_and_contacts_keep_the_guarantees(seed):
    rng = np.random.default_rng(seed)
    joints = random_motion("t2m", 60, seed=seed, speed=rng.uniform(0, 2))
    joints[..., 1] -= joints[..., 1].min() + rng.uniform(-0.05, 0.05)  # on, above or into the floor
    contacts = (rng.random((59, 4)) < rng.uniform(0.2, 0.9)).astype(float)
    lock = foot_lock(joints, contacts, blend_frames=int(rng.integers(0, 5)))
    assert np.all(np.isfinite(lock.joints))
    assert np.abs(bone_lengths(lock.joints)[:, 1:] - TARGET[1:]).max() < 1e-6
    assert _below_floor(lock.joints, joints) < 1e-3
    # these knees turn every way, not as hinges, so "no flip" is: each knee sticks out of its hip-ankle
    # line on the side the input's did (a signed bend about the hips' axis can cross zero legitimately)
    for hip, knee, ankle, _ in LEGS:
        zero = np.zeros((len(joints), 3))
        given = bend_direction(joints[:, hip], joints[:, knee], joints[:, ankle], zero)
        locked = bend_direction(lock.joints[:, hip], lock.joints[:, knee], lock.joints[:, ankle], zero)
        assert np.all(np.sum(given * locked, axis=-1) > -1e-9)
    assert 0 <= lock.max_pelvis_drop <= 0.1 + 1e-12


# -- planted_contacts: which frames the lock gets ------------------------------------------------------
def _feet(contacts: np.ndarray) -> np.ndarray:
    """(T, 2) bool: the feet planted_contacts plants (both channels of a foot always agree)."""
    assert np.array_equal(contacts[:, 0], contacts[:, 1]) and np.array_equal(contacts[:, 2], contacts[:, 3])
    assert set(np.unique(contacts)) <= {0.0, 1.0}
    return contacts[:, [0, 2]] > 0.5


def test_planted_contacts_keep_the_stance_and_drop_the_lifting_heel():
    w = walk()
    feet = _feet(planted_contacts(w.joints, w.contacts))
    assert not np.any(feet & ~w.stance)  # only where the channels said so
    assert feet.sum() >= 0.7 * w.stance.sum()
    # the walk's stance foot rises a few cm before it leaves (a heel lifting): those frames are not planted
    height = w.joints[:, [7, 8], 1] - FOOT_HEIGHT
    assert np.any(w.stance & (height > 0.02))
    assert not np.any(feet & (height > PLANTED_HEIGHT + 1e-9))
    # pinning a lifting heel costs reach: the stance as given lowers the pelvis more than the planted feet do
    lock = foot_lock(w.joints, planted_contacts(w.joints, w.contacts))
    assert lock.max_drift < 1e-9 and lock.max_pelvis_drop < foot_lock(w.joints, w.contacts).max_pelvis_drop


def test_a_foot_planted_on_a_tilted_floor_is_still_planted():
    w = walk()
    flat = _feet(planted_contacts(w.joints, w.contacts))
    tilted = w.joints.copy()
    tilted[..., 1] += 0.02 * tilted[..., 2]  # a 2% slope (as in CMU's walks): the floor rises 8 cm over the walk
    feet = _feet(planted_contacts(tilted, w.contacts))
    assert (feet & flat).sum() >= 0.97 * flat.sum() and not np.any(feet & ~flat)
    # one floor for the whole clip (its lowest) would lose most of them
    height = tilted[:, [7, 8], 1] - tilted[:, [7, 8], 1].min(axis=0)
    assert (flat & (height <= PLANTED_HEIGHT)).sum() < 0.3 * flat.sum()


def test_a_foot_sliding_faster_than_the_threshold_is_not_planted():
    w = walk()
    slow = _feet(planted_contacts(slide(w.joints, w.stance, speed=0.2), w.contacts))
    assert slow.sum() >= 0.7 * w.stance.sum()
    fast = _feet(planted_contacts(slide(w.joints, w.stance, speed=PLANTED_SPEED + 0.05), w.contacts))
    assert not fast.any()
    assert _feet(planted_contacts(slide(w.joints, w.stance, speed=0.35), w.contacts, speed=0.4)).sum() > 0


def test_a_foot_needs_its_channels_its_ankle_and_its_toe_and_three_frames():
    joints = stand(num_frames=30)
    on = np.ones((29, 4))
    assert _feet(planted_contacts(joints, on)).all()
    assert not _feet(planted_contacts(joints, np.zeros((29, 4)))).any()
    toe_only = on.copy()
    toe_only[:, 0] = 0.0  # the left ankle's channel off: the left foot is not planted, the right is
    assert _feet(planted_contacts(joints, toe_only)).tolist() == [[False, True]] * 30
    short = np.zeros((29, 4))
    short[10:12] = 1.0  # two frames
    short[20:23] = 1.0  # three frames
    assert np.flatnonzero(_feet(planted_contacts(joints, short))[:, 0]).tolist() == [20, 21, 22]
    assert np.flatnonzero(_feet(planted_contacts(joints, short, min_frames=1))[:, 0]).tolist() == [10, 11, 20, 21, 22]
    raised = joints.copy()
    raised[12:18, 10, 1] += 0.05  # the left toe lifts 5 cm (the ankle stays down): that foot is not planted there
    feet = _feet(planted_contacts(raised, on))
    assert not feet[12:18, 0].any() and feet[:12, 0].all() and feet[:, 1].all()


def test_planted_contacts_take_either_contact_layout_and_refuse_bad_arguments():
    w = walk(num_frames=40)
    padded = np.concatenate([w.contacts, w.contacts[-1:]], axis=0)
    assert np.array_equal(planted_contacts(w.joints, w.contacts), planted_contacts(w.joints, padded))
    assert planted_contacts(w.joints, w.contacts).shape == (40, 4)
    assert np.array_equal(planted_contacts(w.joints[:1], np.ones((1, 4))), np.zeros((1, 4)))  # no step: no speed
    for kwargs, words in (
        (dict(fps=0), "fps"),
        (dict(height=-0.01), "height"),
        (dict(speed=float("nan")), "speed"),
        (dict(window_s=-1), "window_s"),
        (dict(min_frames=0), "min_frames"),
        (dict(min_frames=1.5), "min_frames"),
    ):
        with pytest.raises(ValueError, match=words):
            planted_contacts(w.joints, w.contacts, **kwargs)
    with pytest.raises(ValueError, match="contacts"):
        planted_contacts(w.joints, w.contacts[:, :2])


# -- kept frames (in-painting) ----------------------------------------------------------------------------
def test_kept_frames_come_back_exactly_and_the_lock_meets_them_without_a_jump():
    w, fitted, _ = _sliding_walk(0)
    keep = np.zeros(len(fitted), bool)
    keep[:30] = keep[90:] = True
    lock = foot_lock(fitted, w.contacts, keep_frames=keep)
    assert np.array_equal(lock.joints[keep], fitted[keep])
    band = np.zeros(len(fitted), bool)
    band[:36] = band[84:] = True  # kept frames and 2 x blend_frames (3) beside them
    assert not lock.planted[band].any() and lock.planted[~band].any()
    on = lock.planted
    assert lock.max_drift < 0.01 and planted_speed(lock.joints, on) * 3 <= planted_speed(fitted, on)
    step_given = np.linalg.norm(np.diff(fitted, axis=0), axis=-1).max(axis=0)
    step_locked = np.linalg.norm(np.diff(lock.joints, axis=0), axis=-1).max(axis=0)
    assert np.all(step_locked <= step_given + 0.05)
    assert np.abs(bone_lengths(lock.joints)[:, 1:] - TARGET[1:]).max() < 1e-6
    with pytest.raises(ValueError, match="keep_frames"):
        foot_lock(fitted, w.contacts, keep_frames=np.zeros(len(fitted), int))
    with pytest.raises(ValueError, match="keep_frames"):
        foot_lock(fitted, w.contacts, keep_frames=np.zeros(3, bool))
    everything = foot_lock(fitted, w.contacts, keep_frames=np.ones(len(fitted), bool))
    assert np.array_equal(everything.joints, fitted) and everything.locked_frames == (0, 0)
