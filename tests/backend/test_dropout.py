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


def test_lanes_of_one_draw_are_independent_of_each_other():
    # Four 16-bit lanes per 64-bit draw: neighbouring elements must not drop together.
    torch.manual_seed(1)
    dropped = (keep_mask((4_000_000,), 0.5) == 0).float().view(-1, 4)
    both = (dropped[:, 0] * dropped[:, 1]).mean().item()
    assert abs(both - 0.25) < 0.002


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


def test_t2m_attention_dropout_averages_to_the_attention_without_it():
    # In training with dropout the T2M's attention takes the explicit path with this mask; over many
    # masks its output must average to the eval output (which takes torch's SDPA).
    from backend.models.t2m import SelfAttention

    torch.manual_seed(0)
    attention = SelfAttention(width=16, heads=2, dropout=0.3)
    x = torch.randn(2, 6, 16)
    mask = torch.ones(2, 6, 6, dtype=torch.bool).tril()
    with torch.no_grad():
        expected, _ = attention.eval()(x, mask)
        attention.train()
        samples = torch.stack([attention(x, mask)[0] for _ in range(4000)])
    assert not torch.allclose(samples[0], expected, atol=1e-3)  # dropout is on in training
    assert torch.allclose(samples.mean(0), expected, atol=0.02)
