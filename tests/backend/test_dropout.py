"""backend.models.dropout: the CPU dropout whose mask comes from 64-bit draws split in four."""

from __future__ import annotations

import pytest
import torch

from backend.models.dropout import Dropout, dropout, keep_mask


@pytest.mark.parametrize("p", [0.05, 0.1, 0.5])
def test_the_mask_drops_a_fraction_p_and_scales_the_rest_to_keep_the_mean(p):
    torch.manual_seed(0)
    mask = keep_mask((1000, 1000), p)
    dropped = (mask == 0).float().mean().item()
    assert abs(dropped - p) < 0.002
    assert torch.allclose(mask[mask != 0], torch.tensor(1 / (1 - p)))
    assert abs(mask.mean().item() - 1.0) < 0.005


def test_the_four_lanes_of_a_draw_drop_independently_and_alike():
    # Four 16-bit lanes per 64-bit draw: each lane must drop at p, and no two lanes of a draw together
    # more often than chance.
    torch.manual_seed(1)
    p = 0.3
    dropped = (keep_mask((4_000_000,), p) == 0).float().view(-1, 4)
    for lane in range(4):
        assert abs(dropped[:, lane].mean().item() - p) < 0.003
    for first in range(4):
        for second in range(first + 1, 4):
            assert abs((dropped[:, first] * dropped[:, second]).mean().item() - p * p) < 0.002


def test_the_mean_is_exactly_kept_for_a_p_the_lanes_round_and_near_one():
    torch.manual_seed(2)
    mask = keep_mask((2_000_000,), 0.123456789)
    assert abs(mask.mean().item() - 1.0) < 0.004
    # near 1: the lanes round p (0.99999 -> 65535 of 65536) and the scale follows; within 2^-17 of 1
    # torch's own mask takes over (about 31 of 8M kept), so the mean is still 1, never 0
    for near_one, bound in ((0.99999, 0.4), (1 - 2**-18, 0.7)):
        assert abs(keep_mask((8_000_000,), near_one).mean().item() - 1.0) < bound
    assert torch.all(keep_mask((10,), 1.0) == 0)


def test_the_mask_is_seeded_by_torchs_generator():
    torch.manual_seed(3)
    first = keep_mask((64, 33), 0.1)
    torch.manual_seed(3)
    assert torch.equal(first, keep_mask((64, 33), 0.1))
    assert not torch.equal(first, keep_mask((64, 33), 0.1))
    generator = torch.Generator().manual_seed(3)
    assert torch.equal(first, keep_mask((64, 33), 0.1, generator=generator))


def test_gradients_flow_through_the_kept_elements_only():
    torch.manual_seed(0)
    x = torch.randn(50, 40, requires_grad=True)
    y = dropout(x, 0.3)
    y.sum().backward()
    kept = y != 0
    assert torch.allclose(x.grad[kept], torch.tensor(1 / 0.7))
    assert torch.all(x.grad[~kept] == 0)


def test_eval_mode_and_zero_probability_leave_the_input_alone_and_one_drops_everything():
    x = torch.randn(8, 8)
    layer = Dropout(0.2).eval()
    assert layer(x) is x
    assert dropout(x, 0.0) is x
    assert torch.all(dropout(x, 1.0) == 0)
    assert Dropout(0.2).state_dict() == {}


@pytest.mark.parametrize("p", [-0.1, 1.5])
def test_a_probability_outside_zero_one_is_refused(p):
    with pytest.raises(ValueError, match="dropout probability"):
        Dropout(p)
    with pytest.raises(ValueError, match="dropout probability"):
        keep_mask((2, 2), p)


def test_t2m_attention_dropout_averages_to_the_attention_without_it(monkeypatch):
    # In training with dropout the T2M's attention takes the explicit path with this mask; over many
    # masks its output must average to the eval output (which takes torch's SDPA).
    import backend.models.t2m as t2m
    from backend.models.t2m import SelfAttention

    torch.manual_seed(0)
    attention = SelfAttention(width=16, heads=2, dropout=0.3)
    x = torch.randn(2, 6, 16)
    mask = torch.ones(2, 6, 6, dtype=torch.bool).tril()
    with torch.no_grad():
        expected, _ = attention.eval()(x, mask)

        def no_sdpa(*args, **kwargs):
            raise AssertionError("training with dropout on the CPU must not take SDPA")

        monkeypatch.setattr(t2m.F, "scaled_dot_product_attention", no_sdpa)
        attention.train()
        samples = torch.stack([attention(x, mask)[0] for _ in range(4000)])
    assert not torch.allclose(samples[0], expected, atol=1e-3)  # dropout is on in training
    error = (samples.mean(0) - expected).abs()
    standard_error = samples.std(0) / 4000**0.5
    assert torch.all(error < 5 * standard_error + 1e-6), (error / standard_error).max()
