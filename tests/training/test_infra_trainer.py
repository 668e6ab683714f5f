"""The shared Trainer on a toy problem: schedules, stop conditions, metrics, bit-exact resume
(also after kill -9 and after a damaged checkpoint)."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from training.infra import LRSchedule, RunDirectory, TrainConfig
from training.infra.checkpoint import checkpoint_dirs

REPO = Path(__file__).resolve().parents[2]

# A toy stage: its data draw from numpy's global RNG and its model uses dropout (torch's RNG), so
# only a resume that restores every RNG and the data position is bit-exact.
TOY_STAGE = """
import sys, time
import numpy as np
import torch
from torch.utils.data import Dataset
from training.infra import RunDirectory, TrainConfig, Trainer, seed_everything, use_deterministic_algorithms


class NoisyLine(Dataset):
    def __len__(self):
        return 24

    def __getitem__(self, index):
        x = torch.tensor([index / 24.0, np.random.rand()], dtype=torch.float32)
        return {"x": x, "y": torch.tensor([3.0 * x[0] - x[1]])}


def step_fn(model, batch, device, step):
    prediction = model(batch["x"])
    loss = (prediction - batch["y"]).pow(2).mean()
    metrics = {"abs_error": (prediction - batch["y"]).abs().mean().detach(), "step_seen": float(step)}
    if step % 2:
        metrics["odd_steps_only"] = 1.0  # a metric some steps do not report
    return loss, metrics


def make_trainer(out, total_steps=40, max_steps=None, max_minutes=None, step_delay=0.0):
    use_deterministic_algorithms(torch.device("cpu"))
    seed_everything(3)
    model = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Dropout(0.2), torch.nn.Linear(16, 1))
    train = TrainConfig(batch_size=5, lr=0.05, total_steps=total_steps, warmup_steps=4, schedule="cosine",
                        checkpoint_every=5, log_every=2, weight_decay=0.01)

    def slow_step(model, batch, device, step):
        time.sleep(step_delay)
        return step_fn(model, batch, device, step)

    run = RunDirectory(out)
    run.write_config({"stage": "toy"})
    return Trainer(run=run, model=model, train=train, dataset=NoisyLine(), collate_fn=None,
                   step_fn=slow_step if step_delay else step_fn, device=torch.device("cpu"), seed=3,
                   max_steps=max_steps, max_minutes=max_minutes, progress=False)


if __name__ == "__main__":
    make_trainer(sys.argv[1], step_delay=0.05).fit(resume=False)
"""


@pytest.fixture
def toy(tmp_path):
    path = tmp_path / "toy_stage.py"
    path.write_text(TOY_STAGE)
    spec = importlib.util.spec_from_file_location("toy_stage", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run_dir / "model.safetensors"))


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for name in wa:
        assert torch.equal(wa[name], wb[name]), name


def test_warmup_is_linear_then_cosine_or_step_decay():
    cosine = LRSchedule(peak_lr=1.0, warmup_steps=4, total_steps=14, kind="cosine")
    assert [cosine.lr_at(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert cosine.lr_at(4) == pytest.approx(1.0)
    assert cosine.lr_at(9) == pytest.approx(0.5)
    assert cosine.lr_at(14) == pytest.approx(0.0)
    step = LRSchedule(peak_lr=1.0, warmup_steps=2, total_steps=100, kind="step", milestones=(10, 20), gamma=0.1)
    assert [step.lr_at(s) for s in (0, 1, 9, 10, 19, 20)] == pytest.approx([0.5, 1.0, 1.0, 0.1, 0.1, 0.01])
    with pytest.raises(ValueError, match="unknown schedule"):
        LRSchedule(peak_lr=1.0, warmup_steps=0, total_steps=1, kind="linear")


def test_loss_falls_and_metrics_are_logged(toy, tmp_path):
    result = toy.make_trainer(tmp_path / "run").fit()
    assert result.step == 40 and result.stop_reason == "finished"
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(2, 41, 2))
    assert {"loss", "lr", "grad_norm", "steps_per_s", "abs_error"} <= records[0].keys()
    # the step function is told the steps taken before it; each metric is averaged over the steps that report it
    assert [r["step_seen"] for r in records[:3]] == [0.5, 2.5, 4.5]
    assert all(r["odd_steps_only"] == 1.0 for r in records)
    assert records[-1]["loss"] < 0.5 * records[0]["loss"]
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_interrupted_run_resumes_bit_exactly(toy, tmp_path):
    toy.make_trainer(tmp_path / "straight").fit()
    first = toy.make_trainer(tmp_path / "resumed", max_steps=13).fit()
    assert first.stop_reason == "max_steps" and first.step == 13
    second = toy.make_trainer(tmp_path / "resumed").fit(resume=True)
    assert second.resumed_from == 13 and second.step == 40
    assert_same_weights(tmp_path / "straight", tmp_path / "resumed")
    steps = [json.loads(line)["step"] for line in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps))  # no step logged twice


def test_resume_falls_back_past_a_corrupt_checkpoint_and_stays_exact(toy, tmp_path):
    toy.make_trainer(tmp_path / "straight").fit()
    toy.make_trainer(tmp_path / "resumed", max_steps=20).fit()
    newest = checkpoint_dirs(tmp_path / "resumed" / "checkpoints")[-1]
    assert newest.name == "step_00000020"
    target = newest / "model.safetensors"
    target.write_bytes(target.read_bytes()[:-7])
    result = toy.make_trainer(tmp_path / "resumed").fit(resume=True)
    assert result.resumed_from == 15
    assert_same_weights(tmp_path / "straight", tmp_path / "resumed")


def test_kill_minus_9_loses_at_most_one_checkpoint_interval(toy, tmp_path):
    run = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    process = subprocess.Popen(
        [sys.executable, str(tmp_path / "toy_stage.py"), str(run)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while not (run / "checkpoints" / "step_00000010").is_dir():
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.01)
        time.sleep(0.12)  # mid-interval (steps take ~0.05 s)
        assert process.poll() is None, "the run ended before it could be killed"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    left = [p.name for p in checkpoint_dirs(run / "checkpoints")]
    assert "step_00000010" in left and "step_00000040" not in left
    toy.make_trainer(tmp_path / "straight").fit()
    result = toy.make_trainer(run).fit(resume=True)
    assert result.resumed_from is not None and result.resumed_from >= 10
    assert_same_weights(tmp_path / "straight", run)


def test_max_minutes_stops_cleanly_with_a_checkpoint(toy, tmp_path):
    result = toy.make_trainer(tmp_path / "timed", total_steps=100000, max_minutes=0.3 / 60, step_delay=0.02).fit()
    assert result.stop_reason == "max_minutes"
    assert 0 < result.step < 100000
    assert checkpoint_dirs(tmp_path / "timed" / "checkpoints")[-1].name == f"step_{result.step:08d}"


def test_precision_settings_choose_bf16_autocast_only_where_asked_and_native():
    from training.infra.device import autocast, cpu_has_native_bf16, uses_bf16

    cpu = torch.device("cpu")
    assert not uses_bf16(cpu, "auto") and not uses_bf16(cpu, "fp32")
    assert uses_bf16(cpu, "bf16") == cpu_has_native_bf16()
    assert uses_bf16(torch.device("cuda"), "auto") and not uses_bf16(torch.device("cuda"), "fp32")
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(batch_size=1, lr=1.0, total_steps=1, warmup_steps=0, precision="fp16")
    layer = torch.nn.Linear(4, 4)
    with autocast(cpu, "bf16"):
        out = layer(torch.randn(2, 4))
    assert out.dtype == (torch.bfloat16 if cpu_has_native_bf16() else torch.float32)


def test_a_run_started_before_a_training_setting_existed_still_resumes(tmp_path):
    from training.infra.run_dir import start_or_resume

    run = RunDirectory(tmp_path / "run")
    train = TrainConfig(batch_size=5, lr=0.05, total_steps=4, warmup_steps=1).to_dict()
    old = {"stage": "toy", "train": {k: v for k, v in train.items() if k != "precision"}}
    start_or_resume(run, old, resume=False, must_match=("train",), is_main=True)
    (run.checkpoints / "step_00000001").mkdir(parents=True)  # progress: from here on it only resumes
    (run.checkpoints / "step_00000001" / "model.safetensors").write_bytes(b"")
    assert (
        start_or_resume(run, {"stage": "toy", "train": train}, resume=True, must_match=("train",), is_main=True)[
            "train"
        ]["precision"]
        == "auto"
    )
    with pytest.raises(ValueError, match="'train' differs"):
        start_or_resume(
            run,
            {"stage": "toy", "train": {**train, "precision": "bf16"}},
            resume=True,
            must_match=("train",),
            is_main=True,
        )
