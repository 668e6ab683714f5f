"""Checkpoints: safetensors + JSON round trip, atomic writes, damage detection, fallback."""

from __future__ import annotations

import json

import pytest
import torch

from training.infra import checkpoint as ckpt
from training.infra.checkpoint import (
    CheckpointError,
    checkpoint_dirs,
    load_checkpoint,
    load_latest_checkpoint,
    save_checkpoint,
)


def trained_pair(seed: int = 0):
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    for _ in range(3):
        loss = model(torch.randn(5, 4)).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model, optimizer


def save(directory, step, model, optimizer, keep_last=2):
    return save_checkpoint(
        directory,
        step,
        model.state_dict(),
        optimizer.state_dict(),
        {"loader": {"epoch": 1, "position": step}},
        keep_last=keep_last,
    )


def test_round_trip_restores_model_optimizer_and_state(tmp_path):
    model, optimizer = trained_pair()
    path = save(tmp_path, 7, model, optimizer)
    assert path.name == "step_00000007"
    assert json.loads((path / "state.json").read_text())["step"] == 7  # plain JSON

    loaded = load_checkpoint(path)
    assert loaded.step == 7 and loaded.state["loader"] == {"epoch": 1, "position": 7}
    fresh, fresh_optimizer = trained_pair(seed=1)
    fresh.load_state_dict(loaded.model)
    fresh_optimizer.load_state_dict(loaded.optimizer)
    for a, b in zip(model.parameters(), fresh.parameters()):
        assert torch.equal(a, b)
    for state_a, state_b in zip(optimizer.state.values(), fresh_optimizer.state.values()):
        assert torch.equal(state_a["exp_avg_sq"], state_b["exp_avg_sq"])
        assert torch.equal(torch.as_tensor(state_a["step"]), torch.as_tensor(state_b["step"]))
    assert fresh_optimizer.param_groups[0]["betas"] == optimizer.param_groups[0]["betas"]


def test_only_the_newest_checkpoints_are_kept(tmp_path):
    model, optimizer = trained_pair()
    for step in (10, 20, 30):
        save(tmp_path, step, model, optimizer, keep_last=2)
    assert [p.name for p in checkpoint_dirs(tmp_path)] == ["step_00000020", "step_00000030"]


@pytest.mark.parametrize("damage", ["truncate", "flip", "state"])
def test_damaged_checkpoint_names_the_file_and_the_previous_one_survives(tmp_path, damage):
    model, optimizer = trained_pair()
    good = save(tmp_path, 10, model, optimizer)
    bad = save(tmp_path, 20, model, optimizer)
    if damage == "truncate":
        target = bad / "model.safetensors"
        target.write_bytes(target.read_bytes()[:-100])
    elif damage == "flip":
        target = bad / "optimizer.safetensors"
        data = bytearray(target.read_bytes())
        data[len(data) // 2] ^= 0xFF
        target.write_bytes(bytes(data))
    else:
        target = bad / "state.json"
        target.write_text(target.read_text()[:40])

    with pytest.raises(CheckpointError, match=str(target)):
        load_checkpoint(bad)
    loaded, errors = load_latest_checkpoint(tmp_path)
    assert loaded.path == good and loaded.step == 10
    assert len(errors) == 1 and str(target) in errors[0]


def test_no_readable_checkpoint_says_what_to_do(tmp_path):
    model, optimizer = trained_pair()
    only = save(tmp_path, 10, model, optimizer)
    (only / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="Delete the damaged"):
        load_latest_checkpoint(tmp_path)


def test_a_failed_write_leaves_no_partial_checkpoint(tmp_path, monkeypatch):
    model, optimizer = trained_pair()
    good = save(tmp_path, 10, model, optimizer)
    real_save_file = ckpt.save_file
    calls = []

    def dies_on_second_file(tensors, filename):
        calls.append(filename)
        if len(calls) == 2:  # the optimizer file: as if the process were killed mid-write
            with open(filename, "wb") as handle:
                handle.write(b"\x00" * 10)
            raise KeyboardInterrupt
        return real_save_file(tensors, filename)

    monkeypatch.setattr(ckpt, "save_file", dies_on_second_file)
    with pytest.raises(KeyboardInterrupt):
        save(tmp_path, 20, model, optimizer)
    assert checkpoint_dirs(tmp_path) == [good]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    assert load_latest_checkpoint(tmp_path)[0].step == 10


def test_stale_temporaries_of_a_killed_writer_are_removed(tmp_path):
    (tmp_path / ".tmp-step_00000020-abc").mkdir()
    (tmp_path / ".tmp-step_00000020-abc" / "model.safetensors").write_bytes(b"partial")
    ckpt.remove_stale_temporaries(tmp_path)
    assert list(tmp_path.iterdir()) == []
    assert load_latest_checkpoint(tmp_path) == (None, [])
