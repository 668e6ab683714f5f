"""backend.generation on a tiny random bundle: lengths, determinism per seed, batch independence,
in-painting keeps its tokens, the placement fit undoes a known rigid motion, what users get
(finish_motion: fitted, feet locked, kept frames as given; features of the final joints), and the
joints -> features boundary never fails with anything but a ValueError (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from backend.bundle import load_bundle, load_lamp_model, load_length_estimator, load_t2m_model, load_vq_model
from backend.generation import (
    ConditionCache,
    GenerationModels,
    align_to_reference,
    decoded_contacts,
    features_of,
    finish_motion,
    frames_from_request,
    generate_features,
    inpaint_features,
    prepare_inpainting_input,
    to_clips,
)
from backend.motion.features import bone_lengths, joints_from_features
from backend.motion.foot_lock import foot_lock, planted_contacts, planted_speed
from backend.motion.plausibility import planted_foot_sliding
from backend.motion.skeleton import T2M
from backend.motion.skeleton_fit import fit_to_skeleton
from backend.motion.synthetic import random_motion
from tests.backend.bundle_helpers import make_tiny_full_bundle
from tests.backend.gait_helpers import slide, stretch, walk

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, one_thread):
    return load_bundle(make_tiny_full_bundle(tmp_path_factory.mktemp("gen")))


@pytest.fixture(scope="module")
def models(bundle):
    return GenerationModels(
        t2m=load_t2m_model(bundle),
        lamp=load_lamp_model(bundle),
        vqvae=load_vq_model(bundle),
        length_estimator=load_length_estimator(bundle),
    )


@pytest.mark.parametrize(
    "seconds,frames,expected",
    [
        (2.0, None, 40),
        (2.05, None, 40),
        (2.1, None, 44),
        (0.01, None, 4),
        (9.8, None, 196),
        (None, 64, 64),
        (None, None, None),
    ],
)
def test_frames_from_request(seconds, frames, expected):
    assert frames_from_request(seconds, frames, fps=20.0) == expected


@pytest.mark.parametrize(
    "seconds,frames,words",
    [
        (10.0, None, "seconds"),
        (-1.0, None, "positive"),
        (float("nan"), None, "positive"),
        (None, 62, "multiple of 4"),
        (None, 200, "multiple of 4"),
        (None, 0, "multiple of 4"),
        (1.0, 20, "not both"),
    ],
)
def test_frames_from_request_rejects(seconds, frames, words):
    with pytest.raises(ValueError, match=words):
        frames_from_request(seconds, frames, fps=20.0)


def test_generation_is_deterministic_per_seed_and_batch_independent(models):
    texts = ["a person walks forward", "a man jumps", "someone waves"]
    batch = generate_features(models, texts, [64, 40, 48], seeds=[3, 4, 5], iterations=3)
    assert batch.motion.shape == (3, 64, 263) and batch.frames.tolist() == [64, 40, 48]
    assert float(batch.motion[1, 40:].abs().max()) == 0.0 and bool((batch.codes[1, 10:] == -1).all())
    again = generate_features(models, texts, [64, 40, 48], seeds=[3, 4, 5], iterations=3)
    assert torch.equal(again.codes, batch.codes)
    alone = generate_features(models, texts[1:2], [40], seeds=[4], iterations=3)
    assert torch.equal(alone.codes[0], batch.codes[1, :10])
    other_seed = generate_features(models, texts[1:2], [40], seeds=[99], iterations=3)
    assert not torch.equal(other_seed.codes, alone.codes)


def test_length_estimator_decides_when_no_length_is_given(models):
    out = generate_features(models, ["a person walks", "a man jumps"], None, seeds=[0, 1], iterations=2)
    minimum = models.length_estimator.config.min_tokens * 4
    assert all(minimum <= f <= 196 and f % 4 == 0 for f in out.frames.tolist())
    without = GenerationModels(models.t2m, models.lamp, models.vqvae, None)
    with pytest.raises(ValueError, match="give seconds or frames"):
        generate_features(without, ["a person walks"], None)


def test_to_clips_denormalises_and_recovers_joints(models, bundle):
    out = generate_features(models, ["a person walks", "a man jumps"], [48, 24], seeds=[0, 1], iterations=2)
    clips = to_clips(out, bundle.normalizer(), "t2m")
    assert [c[0].shape for c in clips] == [(48, 263), (24, 263)]
    assert [c[1].shape for c in clips] == [(48, 22, 3), (24, 22, 3)]
    assert all(c[0].dtype == np.float32 and c[1].dtype == np.float32 for c in clips)
    expected = bundle.normalizer().denormalize(out.motion[1, :24].numpy().astype(np.float64))
    np.testing.assert_allclose(clips[1][0], expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(clips[1][1][0, 0, [0, 2]], 0.0, atol=1e-6)  # recovery starts at the origin


def _walk(frames: int = 60, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = np.linspace(0, 1.5, 22)[None, :, None] * np.array([0.1, 1.0, 0.05])
    drift = np.linspace(0, 1.0, frames)[:, None, None] * np.array([0.0, 0.0, 1.0])
    return base + drift + rng.normal(0, 0.005, (frames, 22, 3)).cumsum(axis=0)


def test_inpainting_keeps_the_tokens_of_the_kept_frames(models, bundle):
    prepared = prepare_inpainting_input(_walk(61), 48, [(0, 16)], bundle.normalizer())
    motion = torch.from_numpy(prepared.motion)[None].repeat(3, 1, 1)
    source, _ = models.vqvae.encode(motion)
    ranges = [[(0, 16)], [(32, 48)], [(0, 8), (40, 48)]]
    out = inpaint_features(models, ["a person sits"] * 3, motion, ranges, seeds=[0, 1, 2], iterations=3)
    assert torch.equal(out.codes[0, :4], source[0, :4])
    assert torch.equal(out.codes[1, 8:], source[1, 8:])
    assert torch.equal(out.codes[2, [0, 1, 10, 11]], source[2, [0, 1, 10, 11]])
    assert not torch.equal(out.codes[0, 4:], source[0, 4:])  # the rest is generated


@pytest.mark.parametrize(
    "keep,words",
    [
        ([], "at least one"),
        ([(0, 80)], "past"),
        ([(5, 3)], "start < end"),
        ([(1, 3)], "no whole"),
        ([(0, 1, 2)], r"\[start, end\]"),
    ],
)
def test_inpainting_input_rejects_bad_ranges(bundle, keep, words):
    with pytest.raises(ValueError, match=words):
        prepare_inpainting_input(_walk(61), 48, keep, bundle.normalizer())


def test_align_to_reference_undoes_a_rigid_motion():
    reference = _walk(30, seed=1)
    angle = 0.7
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    moved = reference @ rotation.T + np.array([2.0, -0.3, -1.0])
    placed = align_to_reference(moved, reference, [(0, 10)])
    np.testing.assert_allclose(placed, reference, atol=1e-9)


def test_condition_cache_is_bounded_and_returns_the_same_conditions(models):
    cache = ConditionCache(models.lamp, models.t2m.config, max_entries=2)
    first = cache(["a", "b"])
    assert len(cache) == 2
    cache(["c"])
    assert len(cache) == 2
    again = cache(["b", "a"])
    assert torch.equal(again[0], first[1])  # "b" is still cached: the very same values
    # "a" was evicted and is computed again, alone this time: the same condition, up to the float
    # rounding of a batch of one against a batch of two (which differs between BLAS kernels)
    torch.testing.assert_close(again[1], first[0], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(again[1], first[1])  # and not another caption's


def test_text_token_condition_is_the_query_condition_then_the_caption_states_zero_padded(models):
    from dataclasses import replace

    from backend.generation import TextConditionEncoder

    lamp = models.lamp
    config = replace(models.t2m.config, text_tokens=lamp.config.max_text_tokens)
    texts = ["a person walks forward and then jumps twice.", "a person waves."]
    raw = TextConditionEncoder(lamp, config)(texts)
    queries = lamp.config.num_queries
    assert raw.shape == (2, queries + config.text_tokens, lamp.bert_config.hidden_size)
    assert torch.allclose(raw[:, :queries], lamp.text_condition(texts), atol=1e-6)
    input_ids, text_mask = lamp.tokenize(texts)
    _, hidden = lamp.text_features(input_ids, text_mask)
    for row in range(2):
        count = int(text_mask[row].sum())
        assert torch.allclose(raw[row, queries : queries + count], hidden[row, :count], atol=1e-6)
        assert not bool(raw[row, queries + count :].any())  # past the caption: zero rows
        assert bool(raw[row, queries : queries + count].any(dim=-1).all())
    with pytest.raises(ValueError, match="max_text_tokens"):
        TextConditionEncoder(lamp, replace(config, text_tokens=lamp.config.max_text_tokens + 1))


def test_counts_leave_the_words_and_follow_as_count_rows(models):
    from dataclasses import replace

    from backend.generation import TextConditionEncoder
    from backend.models.t2m import count_rows

    lamp = models.lamp
    config = replace(models.t2m.config, text_tokens=4, count_tokens=2)
    texts = [
        "a person claps five times.",
        "a person claps three times.",
        "a person claps several times.",
        "someone jumps twice, then waves 3 times",
    ]
    raw = TextConditionEncoder(lamp, config)(texts)
    words = lamp.config.num_queries + config.text_tokens
    assert raw.shape == (4, words + 2, lamp.bert_config.hidden_size)
    # the words are the same caption whatever the count, so only the count rows tell them apart
    assert torch.allclose(raw[0, :words], raw[2, :words], atol=1e-6)
    assert torch.allclose(raw[1, :words], raw[2, :words], atol=1e-6)
    expected = count_rows([[5.0], [3.0], [], [2.0, 3.0]], 2, raw.shape[2])
    assert torch.equal(raw[:, words:], expected)
    plain = TextConditionEncoder(lamp, replace(config, count_tokens=0))(texts)
    assert not torch.allclose(plain[0], plain[1])  # without them the counts stay in the words


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(
    joints=arrays(
        np.float64,
        st.tuples(st.integers(0, 12), st.sampled_from([21, 22]), st.sampled_from([2, 3])),
        elements=st.one_of(st.floats(-5, 5), st.sampled_from([np.nan, np.inf, 1e30])),
    ),
    keep_end=st.integers(1, 16),
)
def test_joints_boundary_fails_only_with_value_errors(bundle, joints, keep_end):
    """Whatever a client sends as joints, conversion either works (finite output) or says why."""
    from backend.service.engine import Engine

    engine = Engine(bundle, device="cpu", batching=False)
    try:
        features = engine.to_features(joints)
    except ValueError:
        pass
    else:
        assert features.shape == (len(joints) - 1, 263) and np.all(np.isfinite(features))
    try:
        prepared = prepare_inpainting_input(joints, 8, [(0, keep_end)], bundle.normalizer())
    except ValueError:
        pass
    else:
        assert prepared.motion.shape == (8, 263) and np.all(np.isfinite(prepared.motion))


def test_bf16_decoding_is_deterministic_per_seed_and_batch_independent(models):
    half = GenerationModels(
        models.t2m, models.lamp, models.vqvae, models.length_estimator, models.conditions, precision="bf16"
    )
    texts = ["a person walks forward", "a man jumps", "someone waves"]
    batch = generate_features(half, texts, [64, 40, 48], seeds=[3, 4, 5], iterations=3)
    assert batch.motion.dtype == torch.float32 and bool((batch.codes[1, 10:] == -1).all())
    assert torch.equal(generate_features(half, texts, [64, 40, 48], seeds=[3, 4, 5], iterations=3).codes, batch.codes)
    alone = generate_features(half, texts[1:2], [40], seeds=[4], iterations=3)
    assert torch.equal(alone.codes[0], batch.codes[1, :10])


def test_bf16_decoding_runs_the_transformer_in_bf16(models):
    seen = []
    hook = models.t2m.head.register_forward_hook(lambda module, inputs, output: seen.append(output.dtype))
    try:
        for precision in ("fp32", "bf16"):
            chosen = GenerationModels(
                models.t2m, models.lamp, models.vqvae, conditions=models.conditions, precision=precision
            )
            out = generate_features(chosen, ["a man jumps"], [40], seeds=[4], iterations=2, guidance=2.0)
            assert out.motion.dtype == torch.float32
    finally:
        hook.remove()
    assert seen == [torch.float32] * 2 + [torch.bfloat16] * 2


def test_unknown_precision_is_refused(models):
    with pytest.raises(ValueError, match="precision must be one of"):
        GenerationModels(models.t2m, models.lamp, models.vqvae, precision="fp16")


# -- what users get: finish_motion -----------------------------------------------------------------------
def _decoded_walk(seed: int = 0):
    """(joints, contacts (T, 4)): a walk as a model decodes it: its bones stretch, its planted feet slide."""
    w = walk(num_frames=80)
    joints = stretch(slide(w.joints, w.stance, speed=0.2), spread=0.05, seed=seed)
    return joints.astype(np.float32), np.repeat(w.stance, 2, axis=1).astype(np.float32)


def _bone_error(joints: np.ndarray) -> np.ndarray:
    """(T,) metres: per frame, the most any bone differs from the t2m skeleton's."""
    target = np.asarray(T2M.bone_lengths)[1:]
    return np.abs(bone_lengths(np.asarray(joints, dtype=np.float64))[:, 1:] - target).max(axis=1)


@pytest.mark.parametrize("seed", [0, 1])
def test_finish_motion_fits_the_skeleton_then_locks_the_planted_feet(seed):
    joints, contacts = _decoded_walk(seed)
    assert _bone_error(joints).max() > 0.02
    finished = finish_motion(joints, contacts)
    assert finished.joints.dtype == np.float32 and finished.joints.shape == joints.shape
    assert _bone_error(finished.joints).max() < 1e-3  # every bone the skeleton's, within 1 mm, every frame
    fit = fit_to_skeleton(joints.astype(np.float64))
    assert finished.fit == pytest.approx(fit.summary())
    expected = foot_lock(fit.joints, planted_contacts(fit.joints, contacts)).joints
    np.testing.assert_allclose(finished.joints, expected, atol=1e-6)
    assert sum(finished.lock["planted_frames"]) > 30 and finished.lock["max_drift"] < 0.01
    planted = planted_contacts(fit.joints, contacts)[:, [0, 2]] > 0.5
    assert planted_speed(fit.joints, planted) > 0.15 and planted_speed(finished.joints, planted) < 0.01
    assert planted_foot_sliding(finished.joints) < planted_foot_sliding(fit.joints)
    off = finish_motion(joints, contacts, foot_lock=False)
    np.testing.assert_allclose(off.joints, fit.joints, atol=1e-6)  # the fitted joints, feet as they were
    assert off.lock is None and off.fit == finished.fit


def test_finish_motion_returns_kept_frames_exactly():
    joints, contacts = _decoded_walk()
    keep = np.zeros(len(joints), bool)
    keep[:30] = keep[54:] = True  # most of the clip, and a taller person's: not the skeleton's bones
    joints[keep] = walk(num_frames=80).joints[keep] * 1.1
    finished = finish_motion(joints, contacts, keep_frames=keep)
    assert np.array_equal(finished.joints[keep], joints[keep])
    assert _bone_error(finished.joints[~keep]).max() < 1e-3 and _bone_error(joints[keep]).min() > 0.01
    assert sum(finished.lock["planted_frames"]) > 0


def test_finish_motion_leaves_other_skeletons_as_decoded():
    joints = random_motion("kit", 30, seed=0).astype(np.float32)
    finished = finish_motion(joints, np.zeros((30, 4)), skeleton="kit")
    assert np.array_equal(finished.joints, joints) and finished.fit is None and finished.lock is None


def test_features_of_are_one_row_per_frame_and_recover_the_joints():
    joints = walk(num_frames=40).joints
    features = features_of(joints)
    assert features.shape == (40, 263)
    recovered = joints_from_features(features)  # in HumanML3D's frame: moved back onto the joints to compare
    np.testing.assert_allclose(align_to_reference(recovered, joints, [(0, 40)]), joints, atol=1e-4)
    assert decoded_contacts(features).shape == (40, 4)
