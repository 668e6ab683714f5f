"""Tiny training-run folders (as training writes them: config.json, weights, mean.npy / std.npy)
and a tiny bundle made from them, for the backend tests. Random weights, tiny BERT: no MiniLM."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from tests.lamp_helpers import make_tiny_bert, make_tiny_vqvae


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_tiny_runs(root: Path, seed: int = 0, num_queries: int = 4) -> tuple[Path, Path]:
    """(vq_run, lamp_run) folders under `root` holding random tiny models."""
    from backend.models.lamp import LampConfig, LampModel

    root = Path(root)
    bert = root / "bert"
    if not bert.is_dir():
        make_tiny_bert(bert, layers=2, hidden=32, heads=4, seed=0)
    vq = make_tiny_vqvae(code_dim=16, num_codes=32, seed=seed)
    vq_run = root / f"vq-{seed}"
    vq_run.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in vq.state_dict().items()}, str(vq_run / "model.safetensors"))
    rng = np.random.default_rng(seed)
    np.save(vq_run / "mean.npy", rng.normal(0, 0.1, 263).astype(np.float32))
    np.save(vq_run / "std.npy", rng.uniform(0.5, 1.5, 263).astype(np.float32))
    (vq_run / "config.json").write_text(json.dumps({
        "stage": "vq", "data": {"skeleton": "t2m", "feature_dim": 263, "num_joints": 22, "fps": 20.0},
        "normalization": {"mean": "mean.npy", "std": "std.npy", "feature_bias": 5.0},
        "model": vq.config.to_dict(),
    }))
    config = LampConfig(bert_path=str(bert), num_queries=num_queries, num_layers=2, code_dim=16, num_codes=32,
                        embed_dim=16, text_pooling="mean")
    torch.manual_seed(seed)
    lamp = LampModel.from_bert(config)
    lamp_run = root / f"lamp-{seed}"
    lamp_run.mkdir()
    save_file({k: v.contiguous() for k, v in lamp.state_dict().items()}, str(lamp_run / "best.safetensors"))
    (lamp_run / "config.json").write_text(json.dumps({
        "stage": "lamp", "data": {"skeleton": "t2m", "feature_dim": 263},
        "builds_on": {"vq": str(vq_run), "vq_weights_sha256": _sha256(vq_run / "model.safetensors")},
        "normalization": {"mean": "mean.npy", "std": "std.npy", "from": "vq run"},
        "max_frames": 196, "model": config.to_dict(),
    }))
    return vq_run, lamp_run


def make_tiny_bundle(root: Path, seed: int = 0) -> Path:
    from backend.bundle import write_bundle

    vq_run, lamp_run = write_tiny_runs(root, seed)
    out = Path(root) / f"bundle-{seed}"
    write_bundle(out, vq_run=vq_run, lamp_run=lamp_run)
    return out


def write_tiny_humanml3d(folder: Path, count: int = 6, seed: int = 0) -> Path:
    """A HumanML3D-layout folder of random feature clips (new_joint_vecs/, texts/, test.txt)."""
    folder = Path(folder)
    (folder / "new_joint_vecs").mkdir(parents=True)
    (folder / "texts").mkdir()
    rng = np.random.default_rng(seed)
    ids = [f"{i:06d}" for i in range(count)]
    for i, clip_id in enumerate(ids):
        frames = int(rng.integers(24, 80))
        np.save(folder / "new_joint_vecs" / f"{clip_id}.npy", rng.normal(0, 1, (frames, 263)).astype(np.float32))
        (folder / "texts" / f"{clip_id}.txt").write_text(
            f"a person walks number {i}#a/DET person/NOUN#0.0#0.0\nsomeone moves {i}#x/X#0.0#0.0\n")
    (folder / "test.txt").write_text("\n".join(ids[: count // 2]) + "\n")
    return folder
