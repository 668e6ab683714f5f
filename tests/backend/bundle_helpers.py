"""Tiny training-run folders (as training writes them: config.json, weights, mean.npy / std.npy)
and tiny bundles made from them, for the backend tests. Random weights, tiny BERT: no MiniLM.

    make_tiny_bundle(root, seed)       vq + lamp
    make_tiny_full_bundle(root, seed)  vq + lamp + t2m (with a length estimator): generation works
    make_tiny_full_bundle(root, seed, with_m2t=True)  + m2t on a tiny random Llama: captioning works
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from backend.files import sha256_file
from tests.lamp_helpers import make_tiny_bert, make_tiny_vqvae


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
    (vq_run / "config.json").write_text(
        json.dumps(
            {
                "stage": "vq",
                "data": {"skeleton": "t2m", "feature_dim": 263, "num_joints": 22, "fps": 20.0},
                "normalization": {"mean": "mean.npy", "std": "std.npy", "feature_bias": 5.0},
                "model": vq.config.to_dict(),
            }
        )
    )
    config = LampConfig(
        bert_path=str(bert),
        num_queries=num_queries,
        num_layers=2,
        code_dim=16,
        num_codes=32,
        embed_dim=16,
        text_pooling="mean",
    )
    torch.manual_seed(seed)
    lamp = LampModel.from_bert(config)
    lamp_run = root / f"lamp-{seed}"
    lamp_run.mkdir()
    save_file({k: v.contiguous() for k, v in lamp.state_dict().items()}, str(lamp_run / "best.safetensors"))
    (lamp_run / "config.json").write_text(
        json.dumps(
            {
                "stage": "lamp",
                "data": {"skeleton": "t2m", "feature_dim": 263},
                "builds_on": {"vq": str(vq_run), "vq_weights_sha256": sha256_file(vq_run / "model.safetensors")},
                "normalization": {"mean": "mean.npy", "std": "std.npy", "from": "vq run"},
                "max_frames": 196,
                "model": config.to_dict(),
            }
        )
    )
    return vq_run, lamp_run


def write_tiny_refined_vq_run(
    root: Path, vq_run: Path, name: str = "vq-refined", perturb: tuple[str, ...] = ("decoder.",)
) -> Path:
    """A decoder-refined VQ run made by hand from `vq_run`, recorded as `python -m training vq
    --refine` records it: the tensors whose names start with `perturb` are changed (a real
    refinement changes only "decoder."; anything else makes a broken one)."""
    import shutil

    from safetensors.torch import load_file

    from backend.models.vqvae import frozen_part_sha256

    vq_run = Path(vq_run)
    source_state = load_file(str(vq_run / "model.safetensors"))
    run = Path(root) / name
    run.mkdir(parents=True)
    for file in ("mean.npy", "std.npy"):
        shutil.copyfile(vq_run / file, run / file)
    generator = torch.Generator().manual_seed(7)
    state = {
        key: (
            value + 0.01 * torch.randn(value.shape, generator=generator)
            if key.startswith(perturb) and value.is_floating_point()
            else value.clone()
        )
        for key, value in source_state.items()
    }
    save_file({k: v.contiguous() for k, v in state.items()}, str(run / "model.safetensors"))
    config = json.loads((vq_run / "config.json").read_text())
    config["refines"] = {
        "run": str(vq_run.resolve()),
        "weights_sha256": sha256_file(vq_run / "model.safetensors"),
        "frozen_sha256": frozen_part_sha256(source_state),
    }
    (run / "config.json").write_text(json.dumps(config))
    return run


def make_tiny_bundle(root: Path, seed: int = 0) -> Path:
    from training.bundle_writer import write_bundle

    vq_run, lamp_run = write_tiny_runs(root, seed)
    out = Path(root) / f"bundle-{seed}"
    write_bundle(out, vq_run=vq_run, lamp_run=lamp_run)
    return out


TINY_T2M = {"width": 32, "layers": 2, "heads": 4, "dropout": 0.0, "iterations": 4}


def write_tiny_t2m_run(
    root: Path, vq_run: Path, lamp_run: Path, seed: int = 0, length_estimator: bool = True, sizes: dict | None = None
) -> Path:
    """A T2M run folder (as training writes it) on the given tiny VQ and LaMP runs: random
    transformer weights (TINY_T2M, or `sizes`) and, optionally, a random length estimator."""
    from backend.models.length_estimator import LengthEstimator, LengthEstimatorConfig
    from backend.models.t2m import MaskedTokenTransformer, T2MConfig

    lamp_config = json.loads((Path(lamp_run) / "config.json").read_text())["model"]
    bert_config = json.loads((Path(lamp_config["bert_path"]) / "config.json").read_text())
    config = T2MConfig(
        num_codes=lamp_config["num_codes"],
        max_tokens=49,
        condition_dim=bert_config["hidden_size"],
        num_queries=lamp_config["num_queries"],
        **(TINY_T2M if sizes is None else sizes),
    )
    torch.manual_seed(seed)
    model = MaskedTokenTransformer(config)
    run = Path(root) / f"t2m-{seed}"
    run.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(run / "model.safetensors"))
    if length_estimator:
        estimator_config = LengthEstimatorConfig(
            input_dim=lamp_config["embed_dim"], hidden=32, max_tokens=49, min_tokens=10
        )
        estimator = LengthEstimator(estimator_config)
        save_file(
            {k: v.contiguous() for k, v in estimator.state_dict().items()}, str(run / "length_estimator.safetensors")
        )
        (run / "length_estimator.json").write_text(
            json.dumps({"config": estimator_config.to_dict(), "train_captions": 0})
        )
    (run / "config.json").write_text(
        json.dumps(
            {
                "stage": "t2m",
                "preset": "tiny",
                "seed": seed,
                "data": {"skeleton": "t2m", "feature_dim": 263, "fps": 20.0, "split": "train"},
                "builds_on": {
                    "vq": str(vq_run),
                    "vq_weights_sha256": sha256_file(Path(vq_run) / "model.safetensors"),
                    "lamp": str(lamp_run),
                    "lamp_weights": str(Path(lamp_run) / "best.safetensors"),
                    "lamp_weights_sha256": sha256_file(Path(lamp_run) / "best.safetensors"),
                },
                "max_frames": 196,
                "model": config.to_dict(),
            }
        )
    )
    return run


def write_tiny_captioner_llm(folder: Path) -> Path:
    """The tiny random Llama of tests/m2t_helpers with its end-of-sequence embedding row zeroed: with
    tied embeddings the EOS logit is then 0 while some random word's is positive, so a random
    captioner never stops at once and its captions are never empty (they run to max_new_tokens)."""
    from safetensors.torch import load_file

    from tests.m2t_helpers import make_tiny_llm

    folder = make_tiny_llm(Path(folder))
    weights = folder / "model.safetensors"
    state = load_file(str(weights))
    eos = json.loads((folder / "config.json").read_text())["eos_token_id"]
    for name, value in state.items():
        if name.endswith("embed_tokens.weight") or name == "lm_head.weight":
            value[eos] = 0.0
    save_file({k: v.contiguous() for k, v in state.items()}, str(weights), metadata={"format": "pt"})
    return folder


TINY_M2T = {
    "lora_rank": 4,
    "lora_alpha": 8,
    "lora_dropout": 0.0,
    "max_caption_tokens": 12,
    "beams": 2,
    "max_new_tokens": 6,
}


def write_tiny_m2t_run(
    root: Path, vq_run: Path, lamp_run: Path, seed: int = 0, m2t_settings: dict | None = None
) -> Path:
    """An M2T run folder (as `python -m training m2t` writes it) on the given tiny LaMP run: a tiny
    random Llama (root/tiny-llm) and a random projection + LoRA adapter (moved off LoRA's zero start).
    `m2t_settings`: more M2TConfig fields (e.g. motion_token_stride; the widths then follow the tiny VQ)."""
    from backend.models.m2t import M2TConfig, build_captioner

    root = Path(root)
    llm = root / "tiny-llm"
    if not (llm / "config.json").is_file():
        write_tiny_captioner_llm(llm)
    lamp_config = json.loads((Path(lamp_run) / "config.json").read_text())["model"]
    bert_config = json.loads((Path(lamp_config["bert_path"]) / "config.json").read_text())
    settings = dict(m2t_settings or {})
    if settings.get("motion_token_stride"):
        from backend.models.vqvae import VQVAEConfig

        vq_config = VQVAEConfig.from_dict(json.loads((Path(vq_run) / "config.json").read_text())["model"])
        settings.setdefault("motion_dim", vq_config.code_dim)
        settings.setdefault("max_motion_tokens", vq_config.tokens_for_frames(196))
    config = M2TConfig(
        llm=str(llm.resolve()),
        query_dim=bert_config["hidden_size"],
        num_queries=lamp_config["num_queries"],
        **{**TINY_M2T, **settings},
    )
    torch.manual_seed(seed)
    captioner = build_captioner(config)
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, param in captioner.named_parameters():
            if param.requires_grad:
                param.add_(0.3 * torch.randn(param.shape, generator=generator))
    run = root / f"m2t-{seed}"
    run.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in captioner.state_dict().items()}, str(run / "model.safetensors"))
    lamp_weights = Path(lamp_run) / "best.safetensors"
    (run / "config.json").write_text(
        json.dumps(
            {
                "stage": "m2t",
                "preset": "tiny",
                "seed": seed,
                "data": {"skeleton": "t2m", "feature_dim": 263, "fps": 20.0, "split": "train"},
                "builds_on": {
                    "lamp": str(lamp_run),
                    "lamp_weights": str(lamp_weights),
                    "lamp_weights_sha256": sha256_file(lamp_weights),
                    "vq": str(vq_run),
                    "vq_weights_sha256": sha256_file(Path(vq_run) / "model.safetensors"),
                },
                "llm": {"source": str(llm.resolve()), "packaged": False, "sha256": None},
                "max_frames": 196,
                "model": config.to_dict(),
            }
        )
    )
    return run


def make_tiny_full_bundle(
    root: Path, seed: int = 0, t2m_sizes: dict | None = None, with_m2t: bool = False, m2t_settings: dict | None = None
) -> Path:
    """A tiny random vq + lamp + t2m bundle (with a length estimator) under `root`, in seconds.
    `t2m_sizes` replaces TINY_T2M (e.g. the small preset's width and depth, for benchmarks). With
    `with_m2t` it also holds a captioner on a tiny random Llama (captions are random words); without,
    captioning answers "no m2t stage" (409 over HTTP). `m2t_settings`: see write_tiny_m2t_run."""
    from training.bundle_writer import write_bundle

    root = Path(root)
    vq_run, lamp_run = write_tiny_runs(root, seed)
    t2m_run = write_tiny_t2m_run(root, vq_run, lamp_run, seed, sizes=t2m_sizes)
    m2t_run = write_tiny_m2t_run(root, vq_run, lamp_run, seed, m2t_settings) if with_m2t else None
    out = root / f"full-bundle-{seed}"
    write_bundle(out, vq_run=vq_run, lamp_run=lamp_run, t2m_run=t2m_run, m2t_run=m2t_run)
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
            f"a person walks number {i}#a/DET person/NOUN#0.0#0.0\nsomeone moves {i}#x/X#0.0#0.0\n"
        )
    (folder / "test.txt").write_text("\n".join(ids[: count // 2]) + "\n")
    return folder
