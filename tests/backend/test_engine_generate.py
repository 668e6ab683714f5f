"""Engine.generate / Engine.inpaint on a tiny random bundle: shapes and seeds, concurrency with
batching off (identical to one client) and on (merged passes, >= 95% of code positions equal)."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import pytest

from backend.generation import features_of, to_clips
from backend.motion.features import bone_lengths
from backend.motion.foot_lock import foot_lock, planted_contacts
from backend.motion.plausibility import planted_foot_sliding
from backend.motion.skeleton import T2M
from backend.motion.skeleton_fit import fit_to_skeleton
from backend.service.engine import Engine, StageMissingError
from tests.backend.bundle_helpers import make_tiny_bundle, make_tiny_full_bundle
from tests.backend.gait_helpers import slide, stretch, walk

pytestmark = pytest.mark.usefixtures("one_thread")

PROMPTS = ["a person walks forward", "a man jumps", "someone waves both hands", "a woman sits down"]


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, one_thread):
    return make_tiny_full_bundle(tmp_path_factory.mktemp("eng"))


def _request(client: int, i: int) -> dict:
    return {
        "texts": [PROMPTS[(client + i) % 4]],
        "frames": 24 + 8 * ((client * 3 + i) % 5),
        "seed": client * 100 + i,
        "iterations": 3,
    }


def test_generate_shapes_seeds_and_defaults(bundle_dir):
    engine = Engine(bundle_dir, device="cpu", batching=False)
    out = engine.generate(["a person walks", "a man jumps"], seconds=2.0, seed=7, samples=3)
    assert [g.text for g in out] == ["a person walks", "a man jumps"]
    for generation in out:
        assert generation.frames == 40 and [s.seed for s in generation.samples] == [7, 8, 9]
        assert generation.guidance == 4.0 and generation.iterations == 4  # the bundle's defaults
        assert generation.joints().shape == (3, 40, 22, 3) and generation.joints().dtype == np.float32
        for sample in generation.samples:
            assert sample.features.shape == (40, 263) and sample.codes.shape == (10,)
            assert np.all(np.isfinite(sample.joints))
    # sample i of one call is the seed + i call of its own
    alone = engine.generate("a man jumps", seconds=2.0, seed=8)[0].samples[0]
    np.testing.assert_array_equal(alone.codes, out[1].samples[1].codes)
    np.testing.assert_allclose(alone.joints, out[1].samples[1].joints, atol=1e-4)
    estimated = engine.generate("a person walks")[0]
    assert 40 <= estimated.frames <= 196 and estimated.frames % 4 == 0
    for bad in (
        dict(samples=0),
        dict(guidance=-1.0),
        dict(iterations=0),
        dict(frames=30),
        dict(seconds=12.0),
        dict(seconds=1.0, frames=20),
    ):
        with pytest.raises(ValueError):
            engine.generate("a person walks", **bad)
    with pytest.raises(ValueError, match="non-empty"):
        engine.generate("   ")


def test_ranked_samples_come_best_first_by_lamps_match(bundle_dir):
    engine = Engine(bundle_dir, device="cpu", batching=False)
    plain = engine.generate("a man jumps", frames=32, seed=3, samples=4, iterations=3)[0]
    ranked = engine.generate("a man jumps", frames=32, seed=3, samples=4, iterations=3, rank=True)[0]
    assert [s.seed for s in plain.samples] == [3, 4, 5, 6]  # every sample has its match; only rank reorders
    assert sorted(s.seed for s in ranked.samples) == [3, 4, 5, 6]
    matches = [sample.match for sample in ranked.samples]
    assert matches == sorted(matches, reverse=True) and len(set(matches)) > 1
    by_seed = {sample.seed: sample for sample in plain.samples}
    text = engine.embed_text(["a man jumps"])[0]
    for sample in ranked.samples:  # the same motions, each scored by its own cosine
        np.testing.assert_array_equal(sample.codes, by_seed[sample.seed].codes)
        assert sample.match == pytest.approx(by_seed[sample.seed].match, abs=1e-6)
        pooled = engine.embed_motion([sample.features], pooled=True)[0]
        cosine = pooled @ text / (np.linalg.norm(pooled) * np.linalg.norm(text))
        assert sample.match == pytest.approx(float(cosine), abs=1e-5)
    source = plain.samples[0].joints
    inpainted = engine.inpaint("a man jumps", source, [(0, 16)], seed=1, samples=3, iterations=3, rank=True)
    assert [s.match for s in inpainted.samples] == sorted((s.match for s in inpainted.samples), reverse=True)


def test_inpaint_continue_and_in_between(bundle_dir):
    engine = Engine(bundle_dir, device="cpu", batching=False)
    source = engine.generate("a person walks", frames=48, seed=1)[0].samples[0].joints
    continued = engine.inpaint("a person sits down", source, keep=[(0, 40)], frames=96, seed=2, samples=2)
    assert continued.frames == 96 and continued.joints().shape == (2, 96, 22, 3)
    in_between = engine.inpaint("a person turns", source, keep=[(0, 16), (32, 44)], seed=3)
    assert in_between.frames == 44  # the input's 47 feature frames, rounded down to 4
    # placed where the input is: the kept frames are the input's own, exactly (neither fitted nor locked)
    for sample in continued.samples:
        assert np.array_equal(sample.joints[:40], source[:40])
    assert np.array_equal(in_between.samples[0].joints[:16], source[:16])
    assert np.array_equal(in_between.samples[0].joints[32:44], source[32:44])
    unaligned = engine.inpaint("a person sits down", source, keep=[(0, 40)], frames=96, seed=2, align=False)
    assert not np.allclose(unaligned.samples[0].joints[:40], source[:40], atol=1e-3)  # the model's, where it put them
    with pytest.raises(ValueError, match="past"):
        engine.inpaint("a person sits", source, keep=[(0, 60)], frames=96)
    with pytest.raises(ValueError, match="joints"):
        engine.inpaint("a person sits", source[:, :21], keep=[(0, 8)])
    bad = source.copy()
    bad[3, 2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        engine.inpaint("a person sits", bad, keep=[(0, 8)])


TARGET = np.asarray(T2M.bone_lengths)


def _rigid(joints: np.ndarray) -> float:
    """metres: the most any bone of joints (T, 22, 3) differs from the t2m skeleton's, over all frames."""
    return float(np.abs(bone_lengths(np.asarray(joints, dtype=np.float64))[:, 1:] - TARGET[1:]).max())


def test_generated_clips_are_fitted_onto_the_skeleton_then_locked(bundle_dir):
    engine = Engine(bundle_dir, device="cpu", batching=False)
    generation = engine.generate("a person walks forward", frames=48, seed=2, samples=2)[0]
    unlocked = engine.generate("a person walks forward", frames=48, seed=2, samples=2, foot_lock=False)[0]
    assert generation.foot_lock is True and unlocked.foot_lock is False
    # the decoded clips of the same seeds, finished by hand: fitted, then locked on the planted contacts
    guidance, iterations = engine._settings(None, None)
    decoded = to_clips(
        engine._run_generation(["a person walks forward"] * 2, [48, 48], [2, 3], guidance, iterations),
        engine._normalizer,
    )
    for (features, joints), sample, plain in zip(decoded, generation.samples, unlocked.samples):
        assert _rigid(sample.joints) < 1e-3 and _rigid(plain.joints) < 1e-3  # every bone within 1 mm, every frame
        assert _rigid(joints) > 0.01  # (the decoded ones are not)
        fit = fit_to_skeleton(joints.astype(np.float64))
        np.testing.assert_allclose(plain.joints, fit.joints, atol=1e-6)  # foot lock off: the fitted joints
        locked = foot_lock(fit.joints, planted_contacts(fit.joints, features[:, 259:263])).joints
        np.testing.assert_allclose(sample.joints, locked, atol=1e-6)
        assert sample.fit == pytest.approx(fit.summary()) and plain.lock is None
        assert set(sample.lock) == {"planted_frames", "max_drift", "max_pelvis_drop", "reverted_frames"}
        # the features are the final joints' (what ranking embeds), one row per frame
        assert sample.features.shape == (48, 263)
        np.testing.assert_allclose(sample.features, features_of(sample.joints), atol=1e-5)


def test_the_engine_locks_planted_feet_with_the_decoded_contacts(bundle_dir, monkeypatch):
    """The tiny bundle's noise plants nothing: a decoded sliding walk stands in for its clips."""
    w = walk(num_frames=48)
    joints = stretch(slide(w.joints, w.stance, speed=0.2), spread=0.05, seed=1).astype(np.float32)
    features = np.zeros((48, 263), np.float32)
    features[:, 259:263] = np.repeat(w.stance, 2, axis=1)
    monkeypatch.setattr(
        "backend.generation.to_clips", lambda generated, *_: [(features, joints)] * len(generated.frames)
    )
    engine = Engine(bundle_dir, device="cpu", batching=False)
    locked = engine.generate("a person walks forward", frames=48)[0].samples[0]
    fitted = engine.generate("a person walks forward", frames=48, foot_lock=False)[0].samples[0]
    assert _rigid(locked.joints) < 1e-3 and _rigid(fitted.joints) < 1e-3
    assert sum(locked.lock["planted_frames"]) > 20 and locked.lock["max_drift"] < 0.01
    assert planted_foot_sliding(fitted.joints) > 0.1
    assert planted_foot_sliding(locked.joints) * 3 < planted_foot_sliding(fitted.joints)
    # in-painting locks the generated frames only: the kept ones are the input's
    source = walk(num_frames=48).joints.astype(np.float32) * 1.1  # a taller person's: not the t2m skeleton
    inpainted = engine.inpaint("a person walks forward", source, keep=[(0, 16)], frames=48).samples[0]
    assert np.array_equal(inpainted.joints[:16], source[:16])
    assert _rigid(inpainted.joints[16:]) < 1e-3 and _rigid(inpainted.joints[:16]) > 0.01
    assert sum(inpainted.lock["planted_frames"]) > 0


def test_bundle_without_t2m_says_so(tmp_path):
    engine = Engine(make_tiny_bundle(tmp_path), device="cpu")
    with pytest.raises(StageMissingError, match="no t2m stage"):
        engine.generate("a person walks", frames=40)


def _run_clients(engine: Engine, clients: int = 8, requests: int = 10) -> dict:
    def client(index: int) -> dict:
        results = {}
        for i in range(requests):
            r = _request(index, i)
            results[(index, i)] = engine.generate(
                r["texts"], frames=r["frames"], seed=r["seed"], iterations=r["iterations"]
            )[0].samples[0]
        return results

    with ThreadPoolExecutor(clients) as pool:
        merged = {}
        for part in pool.map(client, range(clients)):
            merged.update(part)
    return merged


def _single_client(engine: Engine, clients: int = 8, requests: int = 10) -> dict:
    out = {}
    for index in range(clients):
        for i in range(requests):
            r = _request(index, i)
            out[(index, i)] = engine.generate(
                r["texts"], frames=r["frames"], seed=r["seed"], iterations=r["iterations"]
            )[0].samples[0]
    return out


@pytest.fixture(scope="module")
def single_client_results(bundle_dir):
    return _single_client(Engine(bundle_dir, device="cpu", batching=False))


def test_concurrent_clients_without_batching_match_a_single_client(bundle_dir, single_client_results):
    engine = Engine(bundle_dir, device="cpu", batching=False)
    results = _run_clients(engine)
    assert len(results) == 80
    for key, sample in results.items():
        np.testing.assert_array_equal(sample.codes, single_client_results[key].codes)
        np.testing.assert_array_equal(sample.joints, single_client_results[key].joints)


def test_concurrent_clients_with_batching_are_merged_and_match(bundle_dir, single_client_results):
    engine = Engine(bundle_dir, device="cpu", batching=True, batch_window_ms=20)
    try:
        results = _run_clients(engine)
        batches = engine._batcher.batches
    finally:
        engine.close()
    assert len(results) == 80
    assert batches < 80  # some requests shared a forward pass
    equal = total = 0
    for key, sample in results.items():
        reference = single_client_results[key].codes
        assert sample.codes.shape == reference.shape and sample.joints.shape[0] == 4 * len(reference)
        equal += int((sample.codes == reference).sum())
        total += len(reference)
    assert equal / total >= 0.95, equal / total


def test_batcher_keeps_incompatible_settings_apart_and_passes_errors(bundle_dir):
    engine = Engine(bundle_dir, device="cpu", batching=True, batch_window_ms=30)
    try:
        barrier = threading.Barrier(4)
        out = {}

        def call(i):
            barrier.wait()
            out[i] = engine.generate(PROMPTS[i], frames=24, seed=i, iterations=2 + i % 2)[0]

        threads = [threading.Thread(target=call, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert [out[i].iterations for i in range(4)] == [2, 3, 2, 3]
        reference = Engine(bundle_dir, device="cpu", batching=False)
        for i in range(4):
            expected = reference.generate(PROMPTS[i], frames=24, seed=i, iterations=2 + i % 2)[0].samples[0]
            assert (out[i].samples[0].codes == expected.codes).mean() >= 0.95
    finally:
        engine.close()


class _FakeGenerated(NamedTuple):
    motion: list
    frames: list
    codes: list


def _fake_run(calls: list):
    """A run for GenerateBatcher that fails any pass holding the text "bad", else echoes the texts."""

    def run(texts, frames, seeds, guidance, iterations):
        calls.append(list(texts))
        if "bad" in texts:
            raise ValueError("text: a bad text")
        return _FakeGenerated(list(texts), list(frames), list(seeds))

    return run


def test_one_bad_job_fails_alone_and_the_jobs_merged_with_it_are_answered():
    from backend.service.engine import GenerateBatcher

    calls: list = []
    batcher = GenerateBatcher(_fake_run(calls), window_s=0.2)
    try:
        futures = [batcher.submit([text], [24], [i], 0.0, 10) for i, text in enumerate(["walk", "bad", "jump"])]
        assert futures[0].result(timeout=10).motion == ["walk"]
        assert futures[2].result(timeout=10).motion == ["jump"]
        with pytest.raises(ValueError, match="a bad text"):
            futures[1].result(timeout=10)
        assert calls[0] == ["walk", "bad", "jump"]  # they were merged, then run one by one
    finally:
        batcher.close()


def test_a_job_submitted_after_close_fails_at_once():
    from backend.service.engine import GenerateBatcher

    batcher = GenerateBatcher(_fake_run([]), window_s=0.01)
    batcher.close()
    future = batcher.submit(["walk"], [24], [0], 0.0, 10)
    with pytest.raises(RuntimeError, match="closed"):
        future.result(timeout=1)


def test_a_fatal_error_while_rerunning_jobs_one_by_one_still_answers_every_caller():
    from backend.service.engine import GenerateBatcher

    def run(texts, frames, seeds, guidance, iterations):
        if len(texts) > 1:
            raise ValueError("text: a bad text")  # the merged pass fails: each job runs alone
        if texts == ["fatal"]:
            raise SystemExit("the thread is going down")
        return _FakeGenerated(list(texts), list(frames), list(seeds))

    batcher = GenerateBatcher(run, window_s=0.2)
    futures = [batcher.submit([text], [24], [i], 0.0, 10) for i, text in enumerate(["walk", "fatal", "jump"])]
    assert futures[0].result(timeout=10).motion == ["walk"]
    for future in futures[1:]:
        with pytest.raises(SystemExit):
            future.result(timeout=10)
    with pytest.raises(RuntimeError, match="closed"):  # the thread is gone: later jobs fail at once
        batcher.submit(["walk"], [24], [0], 0.0, 10).result(timeout=10)
