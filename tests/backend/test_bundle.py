"""Bundles: written from (tiny) run folders, loaded back identically, and every damage named."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from backend.bundle import BundleError, load_bundle, load_lamp_model, load_vq_model, sha256_file
from backend.service.engine import Engine, StageMissingError
from tests.backend.bundle_helpers import write_tiny_runs
from training.bundle_writer import write_bundle

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return write_tiny_runs(tmp_path_factory.mktemp("runs"))


@pytest.fixture(scope="module")
def bundle_dir(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("b") / "bundle"
    write_bundle(out, vq_run=runs[0], lamp_run=runs[1])
    return out


def _copy(bundle_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(bundle_dir, target)
    return target


def test_layout_and_manifest(bundle_dir):
    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    assert manifest["format_version"] == 1
    assert manifest["skeleton"] == "t2m" and manifest["fps"] == 20.0
    assert manifest["dims"] == {"features": 263, "joints": 22, "embedding": 16, "queries": 4}
    assert set(manifest["stages"]) == {"vq", "lamp"}
    for stage in ("vq", "lamp"):
        assert (bundle_dir / stage / "config.json").is_file()
        assert manifest["stages"][stage]["sha256"] == sha256_file(bundle_dir / stage / "model.safetensors")
    assert "path" in manifest["bert"]  # the tiny BERT is a folder, not a package
    assert not list(bundle_dir.rglob("*.pt")) and not list(bundle_dir.rglob("*.bin"))


def test_round_trip_weights_equal_the_runs(bundle_dir, runs):
    from safetensors.torch import load_file

    bundle = load_bundle(bundle_dir)
    vq = load_vq_model(bundle)
    for name, value in load_file(str(runs[0] / "model.safetensors")).items():
        assert torch.equal(vq.state_dict()[name], value), name
    lamp = load_lamp_model(bundle)
    stored = load_file(str(bundle_dir / "lamp" / "model.safetensors"))
    assert "word_embeddings.weight" not in stored  # referenced from the BERT, not copied
    # stored as float16 (the writer's probe allows it for these weights), loaded back as float32
    assert bundle.stages["lamp"].extra["dtype"] == "float16"
    for name, value in load_file(str(runs[1] / "best.safetensors")).items():
        expected = value if name == "word_embeddings.weight" else value.half().float()
        assert torch.equal(lamp.state_dict()[name], expected), name


def test_normalisation_is_the_vq_runs(bundle_dir, runs):
    normalizer = load_bundle(bundle_dir).normalizer()
    np.testing.assert_allclose(normalizer.std, np.load(runs[0] / "std.npy"), rtol=1e-6)
    np.testing.assert_allclose(normalizer.mean, np.load(runs[0] / "mean.npy"), rtol=1e-6)


def test_engine_embeddings_are_normalised_and_batch_independent(bundle_dir):
    engine = Engine(bundle_dir)
    text = engine.embed_text(["a person walks", "someone jumps"])
    assert text.shape == (2, 16)
    np.testing.assert_allclose(np.linalg.norm(text, axis=1), 1, atol=1e-5)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(40, 263)), rng.normal(size=(24, 263))
    both = engine.embed_motion([a, b])
    assert both.shape == (2, 4, 16)
    np.testing.assert_allclose(both[1], engine.embed_motion([b])[0], atol=1e-5)  # padding changes nothing


def test_engine_accepts_joints(bundle_dir):
    from backend.motion.features import features_from_joints

    engine = Engine(bundle_dir)
    rng = np.random.default_rng(1)
    joints = np.cumsum(rng.normal(0, 0.01, size=(30, 22, 3)), axis=0) + np.linspace(0, 1.5, 22)[None, :, None]
    np.testing.assert_allclose(
        engine.embed_motion([joints]), engine.embed_motion([features_from_joints(joints)]), atol=1e-6
    )
    with pytest.raises(ValueError, match="joints"):
        engine.embed_motion([np.zeros((30, 21, 3))])


def test_missing_stage_is_named(bundle_dir):
    engine = Engine(bundle_dir)
    with pytest.raises(StageMissingError, match="no t2m stage"):
        engine.require_stage("t2m")


def test_missing_file(bundle_dir, tmp_path):
    copy = _copy(bundle_dir, tmp_path)
    (copy / "vq" / "model.safetensors").unlink()
    with pytest.raises(BundleError, match=r"vq/model.safetensors: stage 'vq' file missing"):
        load_bundle(copy)


def test_hash_mismatch(bundle_dir, tmp_path):
    copy = _copy(bundle_dir, tmp_path)
    weights = copy / "lamp" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="hash mismatch for stage 'lamp'"):
        load_bundle(copy)


def test_normalisation_hash_mismatch(bundle_dir, tmp_path):
    copy = _copy(bundle_dir, tmp_path)
    np.save(copy / "std.npy", np.ones(263, dtype=np.float32))
    with pytest.raises(BundleError, match="std.npy: hash mismatch"):
        load_bundle(copy)


def test_dims_mismatch(bundle_dir, tmp_path):
    copy = _copy(bundle_dir, tmp_path)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["dims"]["features"] = 251
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="dims"):
        load_bundle(copy)


def test_config_dims_mismatch(bundle_dir, tmp_path):
    copy = _copy(bundle_dir, tmp_path)
    config = json.loads((copy / "lamp" / "config.json").read_text())
    config["code_dim"] = 99
    (copy / "lamp" / "config.json").write_text(json.dumps(config))
    with pytest.raises(BundleError, match="config"):  # its recorded hash no longer matches
        load_bundle(copy)


def test_unknown_format_version(bundle_dir, tmp_path):
    copy = _copy(bundle_dir, tmp_path)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = 99
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="unknown format_version 99"):
        load_bundle(copy)


def test_missing_bert_folder(runs, tmp_path):
    vq_run, lamp_run = (tmp_path / "vq", tmp_path / "lamp")
    shutil.copytree(runs[0], vq_run)
    shutil.copytree(runs[1], lamp_run)
    bert = tmp_path / "bert"
    shutil.copytree(runs[0].parent / "bert", bert)
    config = json.loads((lamp_run / "config.json").read_text())
    config["model"]["bert_path"] = str(bert)
    (lamp_run / "config.json").write_text(json.dumps(config))
    bundle = write_bundle(tmp_path / "bundle", vq_run=vq_run, lamp_run=lamp_run)
    shutil.rmtree(bert)
    with pytest.raises(BundleError, match="BERT folder is missing"):
        load_lamp_model(bundle)


def test_a_warm_started_lamp_says_whose_weights_it_continued(runs, bundle_dir, tmp_path):
    lamp_run = tmp_path / "lamp"
    shutil.copytree(runs[1], lamp_run)
    config = json.loads((lamp_run / "config.json").read_text())
    config["init_from"] = {"path": "/models/procedural", "weights_sha256": "ab" * 32}
    (lamp_run / "config.json").write_text(json.dumps(config))
    bundle = write_bundle(tmp_path / "bundle", vq_run=runs[0], lamp_run=lamp_run)
    assert bundle.stages["lamp"].extra["init_from"] == config["init_from"]
    assert "init_from" not in load_bundle(bundle_dir).stages["lamp"].extra


def test_writer_refuses_mismatched_runs(runs, tmp_path):
    other_vq, _ = write_tiny_runs(tmp_path / "other", seed=1)
    with pytest.raises(BundleError, match="other VQ weights"):
        write_bundle(tmp_path / "bundle", vq_run=other_vq, lamp_run=runs[1])
    assert not (tmp_path / "bundle").exists()  # nothing half-written
    with pytest.raises(BundleError, match="stage is 'vq', expected 'lamp'"):
        write_bundle(tmp_path / "bundle", vq_run=runs[0], lamp_run=runs[0])


def test_cli_bundle_and_info(runs, tmp_path):
    out = tmp_path / "cli-bundle"
    env_python = [sys.executable, "-m", "backend"]
    made = subprocess.run(  # bundles are written by training's command line, read by the backend's
        [sys.executable, "-m", "training", "bundle", "--vq", str(runs[0]), "--lamp", str(runs[1]), "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert made.returncode == 0, made.stderr
    info = subprocess.run(
        env_python + ["info", "--bundle", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["stages"] == ["lamp", "vq"]
    missing = subprocess.run(
        env_python + ["info", "--bundle", str(tmp_path / "nowhere")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 2 and "bundle folder not found" in missing.stderr
    caption = subprocess.run(
        env_python + ["caption", "x.npy", "--bundle", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert caption.returncode == 2 and "no m2t stage" in caption.stderr


# -- the t2m stage -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def t2m_run(runs, tmp_path_factory):
    from tests.backend.bundle_helpers import write_tiny_t2m_run

    return write_tiny_t2m_run(tmp_path_factory.mktemp("t2m"), runs[0], runs[1])


@pytest.fixture(scope="module")
def full_bundle_dir(runs, t2m_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "bundle"
    write_bundle(out, vq_run=runs[0], lamp_run=runs[1], t2m_run=t2m_run)
    return out


def test_t2m_stage_layout_and_round_trip(full_bundle_dir, t2m_run):
    from safetensors.torch import load_file

    from backend.bundle import load_length_estimator, load_t2m_model

    manifest = json.loads((full_bundle_dir / "manifest.json").read_text())
    entry = manifest["stages"]["t2m"]
    assert entry["sha256"] == sha256_file(full_bundle_dir / "t2m" / "model.safetensors")
    assert set(entry["files"]) == {"length_estimator", "length_estimator_config"}
    for listed in entry["files"].values():
        assert listed["sha256"] == sha256_file(full_bundle_dir / listed["file"])
    run_config = json.loads((t2m_run / "config.json").read_text())
    assert entry["defaults"] == {
        "guidance": run_config["model"]["guidance"],
        "iterations": run_config["model"]["iterations"],
    }
    bundle = load_bundle(full_bundle_dir)
    assert bundle.generation_defaults() == {"guidance": 4.0, "iterations": 4, "max_frames": 196}
    assert bundle.info()["missing_stages"] == ["m2t"]
    model = load_t2m_model(bundle)
    for name, value in load_file(str(t2m_run / "model.safetensors")).items():
        assert torch.equal(model.state_dict()[name], value), name
    estimator = load_length_estimator(bundle)
    for name, value in load_file(str(t2m_run / "length_estimator.safetensors")).items():
        assert torch.equal(estimator.state_dict()[name], value), name


@pytest.mark.parametrize(
    "damage,words",
    [
        (lambda b: (b / "t2m" / "length_estimator.safetensors").write_bytes(b"x"), "hash mismatch for stage 't2m'"),
        (lambda b: (b / "t2m" / "length_estimator.json").unlink(), "length_estimator_config) missing"),
        (lambda b: (b / "t2m" / "model.safetensors").write_bytes(b"x"), "hash mismatch for stage 't2m'"),
    ],
)
def test_damaged_t2m_stage_is_named(full_bundle_dir, tmp_path, damage, words):
    """A damaged optional stage does not make the bundle unusable: it is listed as broken (with the
    reason) and only what needs it is refused, naming the file."""
    from backend.service.engine import Engine, StageBrokenError

    copy = _copy(full_bundle_dir, tmp_path)
    damage(copy)
    with pytest.raises(BundleError, match=words.replace("(", r"\(").replace(")", r"\)")):
        load_bundle(copy)  # a bundle verified whole (the pipeline's check of its target) is refused
    bundle = load_bundle(copy, allow_broken_stages=True)
    assert "t2m" not in bundle.stages and words in bundle.broken["t2m"]
    assert (
        bundle.info()["broken_stages"] == {"t2m": bundle.broken["t2m"]} and "t2m" not in bundle.info()["missing_stages"]
    )
    engine = Engine(copy, device="cpu")  # the engine's way
    with pytest.raises(StageBrokenError, match=words.replace("(", r"\(").replace(")", r"\)")):
        engine.generate("a person walks", frames=8)
    assert engine.embed_text(["a person walks"]).shape[0] == 1  # retrieval still works


def test_t2m_writer_refuses_other_lamp_weights_and_a_t2m_run_as_m2t(runs, t2m_run, tmp_path):
    _, other_lamp = write_tiny_runs(tmp_path / "other", seed=1)
    with pytest.raises(BundleError, match="other LaMP weights"):
        write_bundle(
            tmp_path / "b1", vq_run=runs[0], lamp_run=runs[1], t2m_run=_retarget(t2m_run, other_lamp, tmp_path)
        )
    with pytest.raises(BundleError, match="stage is 't2m', expected 'm2t'"):
        write_bundle(tmp_path / "b2", vq_run=runs[0], lamp_run=runs[1], t2m_run=t2m_run, m2t_run=t2m_run)
    assert not (tmp_path / "b1").exists() and not (tmp_path / "b2").exists()


def _retarget(t2m_run: Path, lamp_run: Path, tmp_path: Path) -> Path:
    """A copy of the T2M run that records another LaMP run's weights."""
    copy = tmp_path / "t2m-other"
    shutil.copytree(t2m_run, copy)
    config = json.loads((copy / "config.json").read_text())
    config["builds_on"]["lamp_weights_sha256"] = sha256_file(lamp_run / "best.safetensors")
    (copy / "config.json").write_text(json.dumps(config))
    return copy


def test_cli_bundle_with_t2m(runs, t2m_run, tmp_path):
    out = tmp_path / "cli-full"
    made = subprocess.run(
        [
            sys.executable,
            "-m",
            "training",
            "bundle",
            "--vq",
            str(runs[0]),
            "--lamp",
            str(runs[1]),
            "--t2m",
            str(t2m_run),
            "--out",
            str(out),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert made.returncode == 0, made.stderr
    assert json.loads(made.stdout)["stages"] == ["lamp", "t2m", "vq"]
    refused = subprocess.run(
        [
            sys.executable,
            "-m",
            "training",
            "bundle",
            "--vq",
            str(runs[0]),
            "--lamp",
            str(runs[1]),
            "--m2t",
            str(t2m_run),
            "--out",
            str(tmp_path / "m2t"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert refused.returncode == 2 and "stage is 't2m', expected 'm2t'" in refused.stderr


# -- a decoder-refined VQ ----------------------------------------------------------------------------
def test_refined_vq_is_accepted_for_runs_trained_on_its_source(runs, t2m_run, tmp_path):
    from safetensors.torch import load_file

    from tests.backend.bundle_helpers import write_tiny_refined_vq_run

    refined = write_tiny_refined_vq_run(tmp_path, runs[0])
    assert sha256_file(refined / "model.safetensors") != sha256_file(runs[0] / "model.safetensors")
    bundle = write_bundle(tmp_path / "bundle", vq_run=refined, lamp_run=runs[1], t2m_run=t2m_run)
    entry = bundle.manifest["stages"]["vq"]
    assert entry["sha256"] == sha256_file(refined / "model.safetensors")  # the refined decoder ships
    assert entry["refines"]["weights_sha256"] == sha256_file(runs[0] / "model.safetensors")
    model = load_vq_model(bundle)
    for name, value in load_file(str(refined / "model.safetensors")).items():
        assert torch.equal(model.state_dict()[name], value), name
    # the refined bundle decodes the same codes differently from the plain one, encodes identically
    plain = load_vq_model(load_bundle(_plain_bundle(runs, tmp_path)))
    motion = torch.randn(1, 16, 263)
    with torch.no_grad():
        codes, _ = model.encode(motion)
        assert torch.equal(codes, plain.encode(motion)[0])
        assert not torch.allclose(model.decode(codes), plain.decode(codes))


def _plain_bundle(runs, tmp_path: Path) -> Path:
    write_bundle(tmp_path / "plain", vq_run=runs[0], lamp_run=runs[1])
    return tmp_path / "plain"


@pytest.mark.parametrize("perturb", [("encoder.",), ("quantizer.codebook",)])
def test_refined_vq_with_changed_encoder_or_codebook_is_refused(runs, tmp_path, perturb):
    from tests.backend.bundle_helpers import write_tiny_refined_vq_run

    broken = write_tiny_refined_vq_run(tmp_path, runs[0], perturb=("decoder.",) + perturb)
    weights = str(broken / "model.safetensors").replace(".", r"\.")
    with pytest.raises(BundleError, match=f"{weights}: encoder or codebook differ"):
        write_bundle(tmp_path / "bundle", vq_run=broken, lamp_run=runs[1])
    assert not (tmp_path / "bundle").exists()


def test_refined_vq_of_another_run_or_without_its_record_is_refused(runs, t2m_run, tmp_path):
    from tests.backend.bundle_helpers import write_tiny_refined_vq_run

    other_vq, _ = write_tiny_runs(tmp_path / "other", seed=1)
    foreign = write_tiny_refined_vq_run(tmp_path, other_vq, name="foreign")
    with pytest.raises(BundleError, match="other VQ weights"):
        write_bundle(tmp_path / "b1", vq_run=foreign, lamp_run=runs[1])
    unrecorded = write_tiny_refined_vq_run(tmp_path, runs[0], name="unrecorded")
    config = json.loads((unrecorded / "config.json").read_text())
    del config["refines"]["frozen_sha256"]
    (unrecorded / "config.json").write_text(json.dumps(config))
    with pytest.raises(BundleError, match="refines.frozen_sha256 missing"):
        write_bundle(tmp_path / "b2", vq_run=unrecorded, lamp_run=runs[1], t2m_run=t2m_run)
    assert not (tmp_path / "b1").exists() and not (tmp_path / "b2").exists()
