"""The m2t stage through the backend, on a tiny random Llama: the bundle references the base LLM
(path + SHA-256) and stores only the adapter, refuses runs trained on other LaMP weights or another
LLM, and names a base LLM that changed; the engine captions joints or features, alone or batched,
greedy or by beam search, from several threads, and says so when the bundle has no m2t stage. The
LaMP stage is stored as float16 when its embeddings stay within 1e-3 cosine of float32."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from backend.bundle import BundleError, load_bundle, load_lamp_model, load_m2t_model
from backend.service.engine import Engine, StageMissingError
from tests.backend.bundle_helpers import make_tiny_full_bundle
from training.bundle_writer import write_bundle

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("cap")


@pytest.fixture(scope="module")
def bundle_dir(root):
    return make_tiny_full_bundle(root, with_m2t=True)


@pytest.fixture(scope="module")
def engine(bundle_dir):
    return Engine(bundle_dir, device="cpu", batching=False)


def _joints(frames: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.01, size=(frames, 22, 3)), axis=0) + np.linspace(0, 1.5, 22)[None, :, None]


def _features(frames: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(frames, 263))


# -- the bundle ---------------------------------------------------------------------------------
def test_m2t_stage_stores_the_adapter_and_references_the_llm(bundle_dir, root):
    from safetensors.torch import load_file

    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    entry = manifest["stages"]["m2t"]
    llm = root / "tiny-llm"
    assert entry["llm"]["path"] == str(llm.resolve()) and len(entry["llm"]["sha256"]) == 64
    stored = load_file(str(bundle_dir / "m2t" / "model.safetensors"))
    assert stored and all(k.startswith("projection.") or ".lora_" in k for k in stored)
    run_weights = load_file(str(root / "m2t-0" / "model.safetensors"))
    assert set(stored) == set(run_weights) and all(torch.equal(stored[k], run_weights[k]) for k in stored)
    # never a copy of the base LLM: no file of the LLM folder, nothing near its size
    assert sorted(p.name for p in (bundle_dir / "m2t").iterdir()) == ["config.json", "model.safetensors"]
    assert (bundle_dir / "m2t" / "model.safetensors").stat().st_size < (llm / "model.safetensors").stat().st_size
    assert load_bundle(bundle_dir).info()["llm"] == entry["llm"]


def test_captioner_loads_with_the_runs_weights(bundle_dir, root):
    from backend.models.m2t import load_captioner

    bundle = load_bundle(bundle_dir)
    captioner = load_m2t_model(bundle)
    config = json.loads((root / "m2t-0" / "config.json").read_text())["model"]
    reference = load_captioner(config, root / "m2t-0" / "model.safetensors")
    queries = torch.randn(3, 4, 32, generator=torch.Generator().manual_seed(0))
    assert captioner.caption(queries, beams=1) == reference.caption(queries, beams=1)


def _patched_run(run: Path, target: Path, edit) -> Path:
    shutil.copytree(run, target)
    config = json.loads((target / "config.json").read_text())
    edit(config)
    (target / "config.json").write_text(json.dumps(config))
    return target


def test_writer_refuses_captioners_that_do_not_fit(root, tmp_path):
    vq_run, lamp_run = root / "vq-0", root / "lamp-0"
    run = root / "m2t-0"
    other_lamp = _patched_run(
        run, tmp_path / "other-lamp", lambda c: c["builds_on"].update(lamp_weights_sha256="0" * 64)
    )
    unrecorded = _patched_run(run, tmp_path / "unrecorded", lambda c: c["builds_on"].pop("lamp_weights_sha256"))
    other_llm = _patched_run(run, tmp_path / "other-llm", lambda c: c["llm"].update(sha256="f" * 64))
    missing_llm = _patched_run(
        run, tmp_path / "missing-llm", lambda c: c["model"].update(llm=str(tmp_path / "no-such-llm"))
    )
    wide = _patched_run(run, tmp_path / "wide", lambda c: c["model"].update(query_dim=64))
    cases = [
        (other_lamp, "other LaMP weights"),
        (unrecorded, "lamp_weights_sha256 missing"),
        (other_llm, "base LLM .* changed"),
        (missing_llm, "no-such-llm not found"),
        (wide, "query_dim 64"),
    ]
    for i, (m2t_run, words) in enumerate(cases):
        with pytest.raises(BundleError, match=words):
            write_bundle(tmp_path / f"b{i}", vq_run=vq_run, lamp_run=lamp_run, m2t_run=m2t_run)
        assert not (tmp_path / f"b{i}").exists()
    with pytest.raises(BundleError, match="stage is 'vq', expected 'm2t'"):
        write_bundle(tmp_path / "b-vq", vq_run=vq_run, lamp_run=lamp_run, m2t_run=vq_run)


def test_writer_refuses_weights_that_are_not_an_adapter(root, tmp_path):
    from safetensors.torch import load_file, save_file

    run = shutil.copytree(root / "m2t-0", tmp_path / "m2t-foreign")
    state = load_file(str(run / "model.safetensors"))
    state["llm.base_model.model.lm_head.weight"] = torch.zeros(4, 4)
    save_file(state, str(run / "model.safetensors"))
    with pytest.raises(BundleError, match="projection and LoRA tensors only"):
        write_bundle(tmp_path / "b", vq_run=root / "vq-0", lamp_run=root / "lamp-0", m2t_run=run)


def test_a_changed_or_missing_base_llm_is_named(root, tmp_path):
    llm = shutil.copytree(root / "tiny-llm", tmp_path / "llm")
    run = _patched_run(root / "m2t-0", tmp_path / "m2t", lambda c: c["model"].update(llm=str(llm)))
    bundle_dir = tmp_path / "bundle"
    write_bundle(bundle_dir, vq_run=root / "vq-0", lamp_run=root / "lamp-0", m2t_run=run)
    config = json.loads((llm / "config.json").read_text())
    config["rms_norm_eps"] = 1e-5 if config.get("rms_norm_eps") != 1e-5 else 1e-6
    (llm / "config.json").write_text(json.dumps(config))
    with pytest.raises(BundleError, match="differs from the one the captioner was trained on"):
        load_m2t_model(load_bundle(bundle_dir))
    shutil.rmtree(llm)
    engine = Engine(bundle_dir, device="cpu")
    with pytest.raises(BundleError, match="captioner LLM is missing"):
        engine.caption([_features(20, 0)])


def test_damaged_m2t_stage_is_named(bundle_dir, tmp_path):
    copy = shutil.copytree(bundle_dir, tmp_path / "copy")
    (copy / "m2t" / "model.safetensors").write_bytes(b"x")
    with pytest.raises(BundleError, match="hash mismatch for stage 'm2t'"):
        load_bundle(copy)
    assert "hash mismatch for stage 'm2t'" in load_bundle(copy, allow_broken_stages=True).broken["m2t"]
    with pytest.raises(BundleError, match="hash mismatch for stage 'm2t'"):
        Engine(copy, device="cpu").caption([_features(20, 0)])
    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    manifest["stages"]["m2t"]["llm"]["sha256"] = "0" * 64
    copy2 = shutil.copytree(bundle_dir, tmp_path / "copy2")
    (copy2 / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="bundle_hash does not match"):  # the LLM's hash is covered
        load_bundle(copy2)


# -- float16 LaMP weights -----------------------------------------------------------------------
def test_lamp_is_stored_as_float16_and_embeds_within_1e3_of_float32(bundle_dir, root):
    from safetensors.torch import load_file

    from backend.bundle import load_vq_model
    from backend.models.lamp import FrozenMotionEncoder, LampConfig, LampModel

    bundle = load_bundle(bundle_dir)
    entry = bundle.stages["lamp"].extra
    assert entry["dtype"] == "float16" and entry["fp16_probe"]["min_cosine"] >= 1 - 1e-3
    stored = load_file(str(bundle_dir / "lamp" / "model.safetensors"))
    assert {v.dtype for v in stored.values() if v.is_floating_point()} == {torch.float16}
    loaded = load_lamp_model(bundle)
    assert {p.dtype for p in loaded.parameters()} == {torch.float32}

    config = json.loads((root / "lamp-0" / "config.json").read_text())["model"]
    reference = LampModel.from_bert(LampConfig.from_dict(config)).eval()
    reference.load_state_dict(load_file(str(root / "lamp-0" / "best.safetensors")))
    for name, value in reference.bundle_state_dict().items():  # every tensor is the run's, rounded once
        assert torch.equal(loaded.state_dict()[name], value.half().float()), name
    encoder = FrozenMotionEncoder(load_vq_model(bundle))
    generator = torch.Generator().manual_seed(3)
    motion, lengths = torch.randn(4, 80, 263, generator=generator), torch.tensor([80, 64, 33, 12])
    texts = ["a person walks", "someone waves", "a man jumps twice", "the person sits"]
    with torch.no_grad():
        tokens = encoder(motion, lengths)
        a, b = (m.encode_motion(tokens.features, tokens.lengths) for m in (reference, loaded))
        pairs = (
            (a.pooled, b.pooled),
            (a.queries, b.queries),
            (reference.encode_text(texts), loaded.encode_text(texts)),
        )
        cosines = [float(torch.nn.functional.cosine_similarity(x, y, dim=-1).min()) for x, y in pairs]
    assert min(cosines) > 1 - 1e-3, cosines


def test_lamp_stays_float32_when_the_probe_fails(root, bundle_dir, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    import training.bundle_writer as writer_module

    monkeypatch.setattr(writer_module, "FP16_MAX_COSINE_LOSS", -1.0)  # no cosine can pass
    out = tmp_path / "bundle"
    write_bundle(out, vq_run=root / "vq-0", lamp_run=root / "lamp-0")
    bundle = load_bundle(out)
    assert bundle.stages["lamp"].extra["dtype"] == "float32"
    run = load_file(str(root / "lamp-0" / "best.safetensors"))
    loaded = load_lamp_model(bundle).state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in run.items())
    fp16 = bundle_dir / "lamp" / "model.safetensors"
    assert (out / "lamp" / "model.safetensors").stat().st_size > 1.9 * fp16.stat().st_size


# -- the engine ---------------------------------------------------------------------------------
def test_caption_joints_and_features_alone_and_batched(engine):
    motions = [_joints(30, 0), _features(50, 1), _joints(12, 2), _features(196, 3)]
    for beams in (1, 2):
        batched = engine.caption(motions, beams=beams)
        assert len(batched) == 4 and all(isinstance(c, str) and c for c in batched)
        alone = [engine.caption(m, beams=beams)[0] for m in motions]
        assert batched == alone
        assert engine.caption(motions, beams=beams) == batched  # deterministic
    assert "m2t" in engine.loaded_stages
    assert engine.info()["captioning"] == {"beams": 2, "max_new_tokens": 6}
    assert engine.caption([motions[0]]) == engine.caption([motions[0]], beams=2)  # the bundle's default
    long = _joints(300, 4)  # cut to the first 196 frames, as in training
    assert engine.caption([long], beams=1) == engine.caption([long[:197]], beams=1)


def test_captions_with_sampled_candidates_are_the_same_alone_and_batched(tmp_path):
    sampling = Engine(
        make_tiny_full_bundle(tmp_path, with_m2t=True, m2t_settings={"rerank_samples": 3}), device="cpu", batching=False
    )
    try:
        motions = [_joints(30, 0), _features(50, 1), _joints(12, 2)]
        batched = sampling.caption(motions, beams=2)
        assert batched == [sampling.caption(m, beams=2)[0] for m in motions]
        assert sampling.caption(motions, beams=2) == batched
    finally:
        sampling.close()


def test_a_captioner_reading_vq_tokens_is_bundled_and_captions_alone_as_batched(tmp_path):
    from safetensors.torch import load_file, save_file

    bundle_dir = make_tiny_full_bundle(tmp_path, with_m2t=True, m2t_settings={"motion_token_stride": 2})
    stored = load_file(str(bundle_dir / "m2t" / "model.safetensors"))
    assert "motion_padding" in stored and any(k.startswith("motion_projection.") for k in stored)
    tokens_engine = Engine(bundle_dir, device="cpu", batching=False)
    motions = [_joints(30, 0), _features(196, 3), _joints(300, 4)]
    batched = tokens_engine.caption(motions, beams=1)
    assert batched == [tokens_engine.caption(m, beams=1)[0] for m in motions]
    assert tokens_engine.caption([motions[2][:197]], beams=1) == batched[2:]
    # a captioner that takes fewer tokens than the VQ stage gives a clip, or of another width, is refused
    run = tmp_path / "m2t-0"
    narrow = _patched_run(run, tmp_path / "narrow", lambda c: c["model"].update(motion_dim=8))
    short = _patched_run(run, tmp_path / "short", lambda c: c["model"].update(max_motion_tokens=48))
    queries_only = _patched_run(run, tmp_path / "queries-only", lambda c: c["model"].update(motion_token_stride=0))
    weightless = _patched_run(queries_only, tmp_path / "weightless", lambda c: c["model"].update(motion_token_stride=2))
    state = load_file(str(weightless / "model.safetensors"))
    save_file({k: v for k, v in state.items() if not k.startswith("motion_")}, str(weightless / "model.safetensors"))
    for i, (m2t_run, words) in enumerate(
        [
            (narrow, "reads 49 VQ tokens of width 8"),
            (short, "reads 48 VQ tokens"),
            (queries_only, "projection and LoRA tensors only"),
            (weightless, "lack a matching motion_projection"),
        ]
    ):
        with pytest.raises(BundleError, match=words):
            write_bundle(tmp_path / f"b-{i}", vq_run=tmp_path / "vq-0", lamp_run=tmp_path / "lamp-0", m2t_run=m2t_run)


def test_max_new_tokens_bounds_the_caption(engine):
    short = engine.caption([_features(40, 5)], beams=1, max_new_tokens=2)[0]
    full = engine.caption([_features(40, 5)], beams=1, max_new_tokens=6)[0]
    assert 1 <= len(short.split()) <= 2 and full.startswith(short)


def test_caption_bad_input(engine):
    with pytest.raises(ValueError, match="joints .* or features"):
        engine.caption([np.zeros((20, 21, 3))])
    with pytest.raises(ValueError, match="at least 4 feature frames"):
        engine.caption([_joints(3, 0)])
    with pytest.raises(ValueError, match="NaN"):
        engine.caption([np.full((20, 263), np.nan)])
    with pytest.raises(ValueError, match="no motions"):
        engine.caption([])
    with pytest.raises(ValueError, match="beams"):
        engine.caption([_features(20, 0)], beams=0)


def test_concurrent_callers_get_the_serial_captions(engine):
    motions = [_features(24 + 8 * i, 10 + i) for i in range(6)]
    serial = [engine.caption([m], beams=1)[0] for m in motions]
    with ThreadPoolExecutor(6) as pool:
        parallel = list(pool.map(lambda m: engine.caption([m], beams=1)[0], motions))
    assert parallel == serial


def test_bundle_without_m2t_says_so(root):
    engine = Engine(make_tiny_full_bundle(root / "plain"), device="cpu")
    with pytest.raises(StageMissingError, match="no m2t stage"):
        engine.caption([_features(20, 0)])
    assert "m2t" in engine.info()["missing_stages"] and "captioning" not in engine.info()
