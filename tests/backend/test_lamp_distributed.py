"""Under torch.distributed the contrastive losses (max over queries, and pooled) use every rank's
batch as negatives, and their gradient (averaged over ranks, as DDP does) equals the
single-process gradient on the whole batch."""

from __future__ import annotations

import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from backend.models.lamp import FrozenMotionEncoder, LampConfig, LampModel
from tests.lamp_helpers import make_tiny_bert, make_tiny_vqvae

TEXTS = ["a man walks forward", "a person jumps", "kicks leg", "a woman sits down"]
WORLD = 2


def _setup(bert_folder: str):
    config = LampConfig(
        bert_path=bert_folder,
        num_queries=4,
        code_dim=16,
        num_codes=32,
        embed_dim=16,
        matching_weight=0,
        text_generation_weight=0,
        motion_generation_weight=0,
        pooled_contrastive_weight=1.0,
    )  # the small preset's term is global too
    torch.manual_seed(0)
    model = LampModel.from_bert(config).eval()  # eval: no dropout, so both runs see the same network
    torch.manual_seed(1)
    tokens = FrozenMotionEncoder(make_tiny_vqvae())(torch.randn(4, 24, 263), torch.tensor([24, 12, 20, 8]))
    ids, text_mask = model.tokenize(TEXTS)
    return model, ids, text_mask, tokens


def _grads(model) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _worker(rank: int, bert_folder: str, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        model, ids, text_mask, tokens = _setup(bert_folder)
        rows = slice(rank * 2, rank * 2 + 2)
        loss = model(ids[rows], text_mask[rows], tokens.features[rows], tokens.lengths[rows]).total
        loss.backward()
        grads = _grads(model)
        for g in grads.values():  # what DDP does
            dist.all_reduce(g)
            g /= WORLD
        mean_loss = loss.detach().clone()
        dist.all_reduce(mean_loss)
        if rank == 0:
            torch.save({"loss": mean_loss / WORLD, "grads": grads}, os.path.join(out_dir, "ddp.pt"))
        dist.barrier()  # no rank tears gloo down while another still talks to it (a SIGABRT under load)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_gathered_contrastive_loss_and_gradient_equal_the_single_process_ones(tmp_path):
    if not dist.is_available():
        pytest.skip("torch.distributed is not available")
    bert_folder = str(make_tiny_bert(tmp_path / "bert"))
    mp.spawn(_worker, args=(bert_folder, _free_port(), str(tmp_path)), nprocs=WORLD, join=True)
    result = torch.load(tmp_path / "ddp.pt")

    model, ids, text_mask, tokens = _setup(bert_folder)
    # The two half-batches' keys are distinct, so the whole-batch loss is the mean of the row losses.
    loss = model(ids, text_mask, tokens.features, tokens.lengths).total
    loss.backward()
    expected = _grads(model)
    assert result["loss"].item() == pytest.approx(loss.item(), rel=1e-5)
    assert set(result["grads"]) == set(expected)
    for name, grad in expected.items():
        error = (result["grads"][name] - grad).norm() / grad.norm().clamp(min=1e-12)
        if name.endswith("key.bias"):  # zero gradient in theory (softmax ignores it): only noise
            continue
        assert error < 1e-2, (name, float(error))


def _ddp_worker(rank: int, bert_folder: str, port: int) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        config = LampConfig(
            bert_path=bert_folder,
            num_queries=4,
            code_dim=16,
            num_codes=32,
            embed_dim=16,
            pooled_contrastive_weight=1.0,
            matching_warmup_steps=1,
        )
        torch.manual_seed(0)
        model = nn.parallel.DistributedDataParallel(LampModel.from_bert(config))
        torch.manual_seed(1)
        tokens = FrozenMotionEncoder(make_tiny_vqvae())(torch.randn(4, 24, 263), torch.tensor([24, 12, 20, 8]))
        ids, text_mask = model.module.tokenize(TEXTS)
        rows = slice(rank * 2, rank * 2 + 2)
        for step in range(3):  # matching alone, then all four: DDP refuses a step that leaves parameters unused
            out = model(
                ids[rows],
                text_mask[rows],
                tokens.features[rows],
                tokens.lengths[rows],
                tokens.codes[rows],
                objectives=config.objectives_at(step),
            )
            out.total.backward()
            if step == 0:  # the idle heads' gradient is an exact zero
                assert not model.module.code_head[1].weight.grad.any() and not model.module.log_temperature.grad.any()
                assert model.module.matching_head.weight.grad.any()
                model.zero_grad(set_to_none=True)
        dist.barrier()
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_trains_through_the_matching_warmup_and_the_switch(tmp_path):
    if not dist.is_available():
        pytest.skip("torch.distributed is not available")
    bert_folder = str(make_tiny_bert(tmp_path / "bert"))
    mp.spawn(_ddp_worker, args=(bert_folder, _free_port()), nprocs=WORLD, join=True)
