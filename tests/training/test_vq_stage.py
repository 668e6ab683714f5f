"""Stage 1 end to end on tiny data: training, resume, the run directory, both skeletons, the
paper preset, the command line and the evaluation."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from backend.models.vqvae import count_parameters
from backend.motion.features import features_from_joints
from backend.motion.normalize import mean_std
from backend.motion.skeleton import get_skeleton
from training.cli.main import main as training_main
from training.infra.checkpoint import checkpoint_dirs
from training.stages.vq import PRESETS, VQRunRequest, load_vq_run, resolve_preset, train_vq

REPO = Path(__file__).resolve().parents[2]
TINY = {
    "num_codes": 32,
    "code_dim": 16,
    "width": 32,
    "window": 32,
    "train.batch_size": 4,
    "train.total_steps": 30,
    "train.warmup_steps": 3,
    "train.lr": 3e-3,
    "train.checkpoint_every": 10,
    "train.log_every": 5,
}


def walking_joints(skeleton_name: str, frames: int, rng: np.random.Generator) -> np.ndarray:
    """(frames, J, 3) a rest pose that walks forward with swinging limbs, in the skeleton's unit."""
    skeleton = get_skeleton(skeleton_name)
    rest = skeleton.rest_joints() / skeleton.unit_scale  # metres
    rest = rest - rest.min(axis=0) * np.array([0, 1, 0])  # feet on the floor
    t = np.arange(frames)[:, None] / skeleton.fps
    speed, freq = rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.5)
    joints = np.repeat(rest[None], frames, axis=0)
    swing = 0.15 * np.sin(2 * np.pi * freq * t + rng.uniform(0, 6, size=(1, skeleton.num_joints)))
    joints[..., 2] += speed * t + swing * (np.arange(skeleton.num_joints) > 0)
    joints[..., 1] += 0.03 * np.sin(4 * np.pi * freq * t)
    return joints * skeleton.unit_scale


def write_corpus(
    root: Path, skeleton: str = "t2m", clips: int = 10, seed: int = 0, joint_frames: tuple[int, int] = (50, 90)
) -> Path:
    """A tiny HumanML3D-layout data folder made with features_from_joints."""
    rng = np.random.default_rng(seed)
    (root / "new_joint_vecs").mkdir(parents=True)
    (root / "texts").mkdir()
    ids, features = [], []
    for index in range(clips):
        clip_id = f"{index:06d}"
        motion = features_from_joints(walking_joints(skeleton, int(rng.integers(*joint_frames)), rng), skeleton)
        np.save(root / "new_joint_vecs" / f"{clip_id}.npy", motion.astype(np.float32))
        (root / "texts" / f"{clip_id}.txt").write_text(
            "a person walks forward#a/DET person/NOUN walk/VERB forward/ADV#0.0#0.0\n"
        )
        ids.append(clip_id)
        features.append(motion)
    mean, std = mean_std(features, skeleton)
    np.save(root / "Mean.npy", mean.astype(np.float32))
    np.save(root / "Std.npy", std.astype(np.float32))
    (root / "train.txt").write_text("\n".join(ids[:-2]) + "\n")
    (root / "test.txt").write_text("\n".join(ids[-2:]) + "\n")
    return root


@pytest.fixture(scope="module")
def t2m_data(tmp_path_factory) -> Path:
    return write_corpus(tmp_path_factory.mktemp("t2m") / "data", "t2m")


def request(data: Path, out: Path, **changes) -> VQRunRequest:
    values = dict(data_dir=data, out_dir=out, progress=False, device="cpu", overrides=dict(TINY))
    values.update(changes)
    return VQRunRequest(**values)


def metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_training_lowers_the_loss_on_a_handful_of_clips(tmp_path):
    # Four training clips of 32 feature frames, each a whole window: every batch holds all of them.
    data = write_corpus(tmp_path / "handful", clips=6, joint_frames=(33, 34))
    overrides = dict(TINY, **{"train.total_steps": 40})
    result = train_vq(request(data, tmp_path / "run", overrides=overrides))
    assert result.step == 40 and result.stop_reason == "finished"
    records = metrics(tmp_path / "run")
    assert records[-1]["recon"] < 0.8 * records[0]["recon"], (records[0], records[-1])


def test_training_writes_the_run_directory(t2m_data, tmp_path):
    result = train_vq(request(t2m_data, tmp_path / "run"))
    assert result.step == 30 and result.stop_reason == "finished"
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["data"]["skeleton"] == "t2m" and config["data"]["feature_dim"] == 263
    assert config["model"]["input_dim"] == 263 and config["model"]["num_joints"] == 22
    assert config["data"]["dir"] == str(t2m_data.resolve())
    assert config["builds_on"] == {}
    assert [p.name for p in checkpoint_dirs(tmp_path / "run" / "checkpoints")] == ["step_00000020", "step_00000030"]


def test_interrupted_run_resumed_matches_an_uninterrupted_one(t2m_data, tmp_path):
    train_vq(request(t2m_data, tmp_path / "straight"))
    train_vq(request(t2m_data, tmp_path / "resumed", max_steps=17))
    # As after a kill -9 between checkpoints: the newest (step 17) is lost, step 10 remains.
    shutil.rmtree(tmp_path / "resumed" / "checkpoints" / "step_00000017")
    result = train_vq(request(t2m_data, tmp_path / "resumed", resume=True))
    assert result.resumed_from == 10
    straight = load_file(str(tmp_path / "straight" / "model.safetensors"))
    resumed = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    assert straight.keys() == resumed.keys()
    for name in straight:
        assert torch.equal(straight[name], resumed[name]), name


def test_an_existing_run_needs_resume_and_matching_settings(t2m_data, tmp_path):
    train_vq(request(t2m_data, tmp_path / "run", max_steps=5))
    with pytest.raises(FileExistsError, match="--resume"):
        train_vq(request(t2m_data, tmp_path / "run"))
    changed = dict(TINY, **{"train.lr": 1e-2})
    with pytest.raises(ValueError, match="'train' differs"):
        train_vq(request(t2m_data, tmp_path / "run", resume=True, overrides=changed))
    other = tmp_path / "other_corpus"
    shutil.copytree(t2m_data, other)  # the same clips elsewhere: still not the data the run recorded
    with pytest.raises(ValueError, match="'data' differs"):
        train_vq(request(other, tmp_path / "run", resume=True))


def test_a_run_with_only_checkpoints_names_a_weights_file(t2m_data, tmp_path):
    """A run killed before its final weights: loading it takes the newest checkpoint, and the
    weights it names are a file (the later stages hash them)."""
    from training.infra.files import sha256_file

    train_vq(request(t2m_data, tmp_path / "run", max_steps=5))
    (tmp_path / "run" / "model.safetensors").unlink()
    trained = load_vq_run(tmp_path / "run")
    assert trained.weights.is_file() and len(sha256_file(trained.weights)) == 64


def test_file_system_errors_and_bad_numbers_are_one_line_exit_2(t2m_data, tmp_path, capsys):
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where a folder is needed")
    assert (
        training_main(
            [
                "vq",
                "--data",
                str(t2m_data),
                "--out",
                str(blocked / "run"),
                "--device",
                "cpu",
                "--no-progress",
                "--max-steps",
                "1",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(SystemExit) as stopped:
        training_main(["vq", "--data", str(t2m_data), "--out", str(tmp_path / "r"), "--max-minutes", "nan"])
    assert stopped.value.code == 2 and "positive number" in capsys.readouterr().err
    assert (
        training_main(
            [
                "eval",
                "vq",
                "--run",
                str(tmp_path / "r"),
                "--data",
                str(t2m_data),
                "--json",
                str(tmp_path / "nowhere" / "vq.json"),
            ]
        )
        == 2
    )
    assert "does not exist" in capsys.readouterr().err  # said before evaluating anything


def test_command_line_trains_evaluates_and_reports_errors(t2m_data, tmp_path, capsys, monkeypatch):
    # The command line has no tiny preset: shrink `small` for this test only.
    import training.stages.vq as stage

    monkeypatch.setitem(stage.PRESETS, "small", resolve_preset("small", TINY))
    run = tmp_path / "run"
    assert (
        training_main(
            ["vq", "--data", str(t2m_data), "--out", str(run), "--max-steps", "8", "--device", "cpu", "--no-progress"]
        )
        == 0
    )
    assert training_main(["vq", "--data", str(t2m_data), "--out", str(run), "--device", "cpu", "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err

    figures_path = tmp_path / "vq.json"
    assert (
        training_main(
            ["eval", "vq", "--run", str(run), "--data", str(t2m_data), "--json", str(figures_path), "--device", "cpu"]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "| MPJPE, root-aligned (mm) |" in table and "| codebook usage |" in table
    figures = json.loads(figures_path.read_text())
    assert {"mpjpe_mm", "recon_l1", "codebook_usage", "perplexity", "global_mpjpe_mm"} <= figures.keys()
    assert figures["mpjpe_mm"] > 0 and figures["global_mpjpe_mm"] >= figures["mpjpe_mm"] * 0.5
    assert 0 < figures["codebook_usage"] <= 1 and 1 <= figures["perplexity"] <= 32
    assert figures["clips"] == 2

    assert training_main(["eval", "vq", "--run", str(tmp_path / "missing"), "--data", str(t2m_data)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_a_tiny_run_on_a_kit_corpus_works(tmp_path):
    data = tmp_path / "kit"
    assert training_main(["corpus", "--out", str(data), "--motions", "20", "--skeleton", "kit", "--workers", "1"]) == 0
    result = train_vq(request(data, tmp_path / "run", max_steps=6))
    assert result.step == 6
    trained = load_vq_run(tmp_path / "run")
    assert trained.config["data"]["skeleton"] == "kit"
    assert trained.model.config.input_dim == 251 and trained.model.config.num_joints == 21
    assert trained.model.config.position_slice == slice(4, 64)

    from training.data import HumanML3DReader
    from training.eval.vq_metrics import evaluate_vq

    reader = HumanML3DReader(data)
    clips = [reader.features(c) for c in reader.clips("test", captions=False, min_frames=16, max_frames=None)]
    figures = evaluate_vq(trained.model, clips, trained.normalizer, "kit")
    assert np.isfinite(figures.mpjpe_mm) and figures.frames > 0


def test_paper_preset_builds_the_paper_sizes_and_runs_one_step(t2m_data, tmp_path):
    paper = PRESETS["paper"]
    assert (paper.num_codes, paper.code_dim, paper.width, paper.depth, paper.down_layers) == (512, 512, 512, 3, 2)
    result = train_vq(
        request(t2m_data, tmp_path / "paper", preset="paper", max_steps=1, overrides={"train.batch_size": 2})
    )
    assert result.step == 1
    trained = load_vq_run(tmp_path / "paper")
    assert tuple(trained.model.quantizer.codebook.shape) == (512, 512)
    assert trained.model.config.dilations == (9, 3, 1) and trained.model.config.downsample == 4
    assert count_parameters(trained.model) > 19_000_000


def test_torchrun_with_two_cpu_processes_runs_two_steps_and_writes_one_checkpoint(t2m_data, tmp_path):
    script = tmp_path / "ddp_vq.py"
    script.write_text(
        "import sys, json, torch\n"
        "from pathlib import Path\n"
        "import torch.distributed as dist\n"
        "from training.stages import vq\n"
        "from training.infra import trainer as trainer_module\n"
        "fit = trainer_module.Trainer.fit\n"
        "def fit_and_dump(self, resume=False):\n"
        "    result = fit(self, resume)\n"
        "    digest = [float(p.detach().double().sum()) for p in self.model.parameters()]\n"
        "    codebook = float(self.model.quantizer.codebook.double().sum())\n"
        "    Path(sys.argv[2], f'rank{self.context.rank}.json').write_text(json.dumps([digest, codebook, self.context.world_size]))\n"
        "    return result\n"
        "trainer_module.Trainer.fit = fit_and_dump\n"
        f"overrides = {TINY!r}\n"
        "overrides['train.batch_size'] = 2\n"
        "overrides['train.log_every'] = 1\n"
        "vq.train_vq(vq.VQRunRequest(Path(sys.argv[1]), Path(sys.argv[2]), max_steps=2, progress=False,\n"
        "                            device='cpu', overrides=overrides))\n"
    )
    run = tmp_path / "ddp"
    env = {"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            str(script),
            str(t2m_data),
            str(run),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert [p.name for p in checkpoint_dirs(run / "checkpoints")] == ["step_00000002"]
    assert len(metrics(run)) == 2  # rank 0 logs, once per step
    rank0 = json.loads((run / "rank0.json").read_text())
    rank1 = json.loads((run / "rank1.json").read_text())
    assert rank0[2] == rank1[2] == 2
    assert rank0[0] == rank1[0] and rank0[1] == rank1[1]  # parameters and codebook agree across ranks
    state = json.loads((run / "checkpoints" / "step_00000002" / "state.json").read_text())
    assert state["world_size"] == 2 and len(state["rng"]) == 2


def test_decoder_refinement_keeps_the_codes_and_improves_the_decoder(t2m_data, tmp_path):
    from training.stages.vq import frozen_part_sha256

    train_vq(request(t2m_data, tmp_path / "base"))
    base = load_vq_run(tmp_path / "base")
    refined_request = request(
        t2m_data, tmp_path / "refined", refine=tmp_path / "base", overrides={**TINY, "refine_steps": 40}
    )
    train_vq(refined_request)
    refined = load_vq_run(tmp_path / "refined")

    base_state, refined_state = base.model.state_dict(), refined.model.state_dict()
    for name, tensor in base_state.items():
        if name.startswith(("encoder.", "quantizer.")):
            assert torch.equal(tensor, refined_state[name]), name  # bit-identical: later stages stay valid
    assert any(not torch.equal(base_state[n], refined_state[n]) for n in base_state if n.startswith("decoder."))
    config = json.loads((tmp_path / "refined" / "config.json").read_text())
    assert config["refines"]["frozen_sha256"] == frozen_part_sha256(base_state)
    assert config["train"]["total_steps"] == 40

    # the same codes decode closer to the motion than before
    windows = [
        torch.from_numpy(base.normalizer.normalize(np.load(p)[:32]).astype(np.float32))
        for p in sorted((t2m_data / "new_joint_vecs").glob("*.npy"))
    ]
    motion = torch.stack(windows)
    with torch.no_grad():
        codes_before, _ = base.model.encode(motion)
        codes_after, _ = refined.model.encode(motion)
        error_before = (base.model.decode(codes_before) - motion).abs().mean()
        error_after = (refined.model.decode(codes_after) - motion).abs().mean()
    assert torch.equal(codes_before, codes_after)
    assert error_after < error_before

    with pytest.raises(ValueError, match="differs"):  # resuming with another source is refused
        train_vq(
            request(
                t2m_data,
                tmp_path / "refined",
                refine=tmp_path / "refined",
                resume=True,
                overrides={**TINY, "refine_steps": 40},
            )
        )


def test_the_foot_velocity_term_makes_the_refined_feet_step_as_the_data_does(t2m_data, tmp_path):
    """With the term the decoded feet's world-space velocity error falls below that of the same
    refinement without it; the weight is recorded in the run and the term logged."""
    from training.foot_velocity import foot_velocity_loss

    train_vq(request(t2m_data, tmp_path / "base"))
    errors = {}
    for weight in (0.0, 2.0):
        out = tmp_path / f"refined-{weight}"
        overrides = {**TINY, "refine_steps": 100, "refine_foot_velocity_weight": weight}
        train_vq(request(t2m_data, out, refine=tmp_path / "base", overrides=overrides))
        refined = load_vq_run(out)
        config = json.loads((out / "config.json").read_text())
        assert config["refines"].get("foot_velocity_weight") == (weight or None)
        assert "foot_velocity" in metrics(out)[-1]
        n = refined.normalizer
        clips = [np.load(p)[:32] for p in sorted((t2m_data / "new_joint_vecs").glob("*.npy"))]
        motion = torch.from_numpy(np.stack([n.normalize(c) for c in clips]).astype(np.float32))
        with torch.no_grad():
            codes, _ = refined.model.encode(motion)
            decoded = refined.model.decode(codes).double().numpy()
        errors[weight] = foot_velocity_loss(
            torch.from_numpy(n.denormalize(decoded)),
            torch.from_numpy(np.stack(clips)),
            torch.ones(len(clips), 32, dtype=torch.bool),
            get_skeleton("t2m"),
        ).item()
    assert errors[2.0] < 0.9 * errors[0.0], errors
