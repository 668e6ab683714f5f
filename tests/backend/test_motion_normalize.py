"""Mean/Std statistics and the normaliser."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backend.motion.features import feature_layout, features_from_joints
from backend.motion.normalize import Normalizer, downweight_std, mean_std
from backend.motion.synthetic import random_motion

REF = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "humanml3d_ref"
needs_ref = pytest.mark.skipif(not (REF / "Std.npy").is_file(), reason="../shared/data/humanml3d_ref is absent")


def _clips(n: int = 4) -> list[np.ndarray]:
    return [features_from_joints(random_motion("t2m", 30 + 5 * s, seed=s)) for s in range(n)]


def test_mean_std_averages_std_within_each_block():
    clips = _clips()
    mean, std = mean_std(clips, "t2m")
    data = np.concatenate(clips)
    assert np.allclose(mean, data.mean(axis=0))
    per_dim = data.std(axis=0)
    layout = feature_layout("t2m")
    for block in layout.blocks():
        assert np.allclose(std[block], per_dim[block].mean())
    assert std.shape == (263,)


@needs_ref
def test_humanml3d_std_has_the_same_block_structure_and_no_downweighting():
    std = np.load(REF / "Std.npy")
    mean = np.load(REF / "Mean.npy")
    layout = feature_layout("t2m")
    for block in layout.blocks():
        assert np.ptp(std[block]) < 1e-6 * max(1.0, std[block].max()), block
    # the contact std is sqrt(p (1 - p)) of the contact mean: the plain statistic, not divided by 5
    contacts = layout.foot_contacts
    p = mean[contacts].mean()
    assert abs(std[contacts][0] - np.sqrt(p * (1 - p))) < 0.01


def test_nan_clips_are_skipped_and_counted():
    clips = _clips(3)
    bad = clips[1].copy()
    bad[3, 10] = np.nan
    with pytest.warns(UserWarning, match="skipped 1 clip"):
        mean, _ = mean_std([clips[0], bad, clips[2]], "t2m")
    assert np.allclose(mean, np.concatenate([clips[0], clips[2]]).mean(axis=0))
    with pytest.raises(ValueError, match="clip 0"):
        mean_std([np.zeros((5, 10))], "t2m")


def test_normalizer_round_trip_and_unit_statistics():
    clips = _clips()
    mean, std = mean_std(clips)
    normalizer = Normalizer.from_statistics(mean, std, "t2m")
    data = np.concatenate(clips)
    normalized = normalizer.normalize(data)
    assert np.allclose(normalizer.denormalize(normalized), data)
    assert np.allclose(normalized.mean(axis=0), 0.0, atol=1e-9)
    batch = np.stack([clips[0][:20], clips[1][:20]])
    assert np.allclose(normalizer.denormalize(normalizer.normalize(batch)), batch)


def test_training_downweighting_divides_root_and_contact_std_by_five():
    mean, std = mean_std(_clips())
    weighted = Normalizer.from_statistics(mean, std, "t2m", feature_bias=5.0)
    layout = feature_layout("t2m")
    assert np.allclose(weighted.std[0:4], std[0:4] / 5)
    assert np.allclose(weighted.std[layout.foot_contacts], std[layout.foot_contacts] / 5)
    middle = slice(4, layout.foot_contacts.start)
    assert np.array_equal(weighted.std[middle], std[middle])
    assert np.allclose(downweight_std(std, "t2m", 5.0), weighted.std)


def test_zero_std_is_guarded():
    joints = random_motion("t2m", 30, seed=0, speed=0.0, joint_amplitude=0.0, max_turn=0.0)
    clip = features_from_joints(joints)  # standing still: the contacts are constant
    mean, std = mean_std([clip])
    layout = feature_layout("t2m")
    assert np.all(std[layout.foot_contacts] == 0)
    normalizer = Normalizer.from_statistics(mean, std, "t2m", feature_bias=5.0)
    out = normalizer.normalize(clip)
    assert np.all(np.isfinite(out))
    assert np.allclose(out[:, layout.foot_contacts], 0.0)


def test_normalizer_files_round_trip_and_errors(tmp_path):
    mean, std = mean_std(_clips(2))
    normalizer = Normalizer.from_statistics(mean, std, "t2m", feature_bias=5.0)
    normalizer.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mean.npy", "std.npy"]
    loaded = Normalizer.from_files(tmp_path / "mean.npy", tmp_path / "std.npy", "t2m")
    assert np.allclose(loaded.std, normalizer.std, rtol=1e-6)
    with pytest.raises(ValueError, match="missing.npy: file not found"):
        Normalizer.from_files(tmp_path / "missing.npy", tmp_path / "std.npy")
    np.save(tmp_path / "short.npy", np.zeros(10))
    with pytest.raises(ValueError, match="short.npy: expected shape"):
        Normalizer.from_files(tmp_path / "short.npy", tmp_path / "std.npy")
    with pytest.raises(ValueError, match="expected features"):
        normalizer.normalize(np.zeros((3, 251)))


@needs_ref
def test_reference_statistics_normalise_real_features_to_moderate_values():
    cmu = REF.parent / "cmu_kit14" / "new_joint_vecs"
    if not cmu.is_dir():
        pytest.skip("../shared/data/cmu_kit14 is absent")
    normalizer = Normalizer.from_files(REF / "Mean.npy", REF / "Std.npy", "t2m")
    data = np.concatenate([np.load(p) for p in sorted(cmu.glob("*.npy"))])
    normalized = normalizer.normalize(data)
    # real CMU motion in HumanML3D's own statistics: centred near 0, spread near 1
    assert np.abs(normalized.mean()) < 0.5
    assert 0.3 < normalized.std() < 2.0
