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

from backend.bundle import (BundleError, load_bundle, load_lamp_model, load_vq_model, sha256_file,
                            write_bundle)
from backend.engine import Engine, StageMissingError
from tests.backend.bundle_helpers import write_tiny_runs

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
    for name, value in load_file(str(runs[1] / "best.safetensors")).items():
        assert torch.equal(lamp.state_dict()[name], value), name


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
    np.testing.assert_allclose(engine.embed_motion([joints]),
                               engine.embed_motion([features_from_joints(joints)]), atol=1e-6)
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
    made = subprocess.run(env_python + ["bundle", "--vq", str(runs[0]), "--lamp", str(runs[1]), "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    info = subprocess.run(env_python + ["info", "--bundle", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["stages"] == ["lamp", "vq"]
    missing = subprocess.run(env_python + ["info", "--bundle", str(tmp_path / "nowhere")], cwd=REPO,
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "bundle folder not found" in missing.stderr
    caption = subprocess.run(env_python + ["caption", "x.npy", "--bundle", str(out)], cwd=REPO,
                             capture_output=True, text=True, timeout=120)
    assert caption.returncode == 2 and "no m2t stage" in caption.stderr
