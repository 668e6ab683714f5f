"""The masked token transformer: attention masks checked on the attention weights, the masking
schedule and corruption, the loss, guidance, generation and in-painting."""

from __future__ import annotations

import math

import pytest
import torch

from backend.models.numerals import count_features
from backend.models.t2m import (
    MaskedTokenTransformer,
    T2MConfig,
    attention_mask,
    choose_masked_positions,
    corrupt_codes,
    count_rows,
    guided_logits,
    inpainting_mask,
    make_generators,
    mask_counts,
    masked_token_loss,
    top_k_filter,
    top_k_noisy_argmax,
)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def tiny_config(**changes) -> T2MConfig:
    values = dict(
        num_codes=16,
        max_tokens=12,
        condition_dim=8,
        num_queries=5,
        width=32,
        layers=2,
        heads=4,
        dropout=0.0,
        iterations=4,
        guidance=2.0,
    )
    values.update(changes)
    return T2MConfig(**values)


def tiny_model(seed: int = 0, **changes) -> MaskedTokenTransformer:
    torch.manual_seed(seed)
    return MaskedTokenTransformer(tiny_config(**changes)).eval()


def condition_for(model, batch: int, seed: int = 1) -> torch.Tensor:
    torch.manual_seed(seed)
    return model.prepare_condition(torch.randn(batch, model.config.num_queries, model.config.condition_dim))


@pytest.mark.parametrize("condition_mode", ["pooled", "queries"])
def test_causal_attention_weights_and_padding(condition_mode):
    model = tiny_model(condition_mode=condition_mode)
    lengths = torch.tensor([12, 7])
    tokens = torch.randint(0, 16, (2, 12))
    cond = condition_for(model, 2)
    with torch.no_grad():
        out = model(tokens, lengths, cond, attention="causal", keep_probs=True)
    prefix = model.config.prefix_length
    for probs in out.attention:  # (B, heads, L, L)
        codes = probs[:, :, prefix:, prefix:]
        later = torch.ones(12, 12, dtype=torch.bool).triu(1)
        assert float(codes[:, :, later].abs().max()) == 0.0  # i gets nothing from j > i
        assert float(probs[1, :, :, prefix + 7 :].abs().max()) == 0.0  # padding columns get nothing
        assert float(probs[:, :, :prefix, prefix:].abs().max()) == 0.0  # prefix sees only the prefix
        assert float(codes[0, :, 11, :11].sum()) > 0  # earlier positions are seen
        assert torch.allclose(probs.sum(-1), torch.ones(()), atol=1e-5)
    # the explicit path and the fused one agree
    fused = model(tokens, lengths, cond, attention="causal").logits
    assert torch.allclose(fused, out.logits, atol=1e-5)


def test_bidirectional_attention_sees_later_real_tokens_but_not_padding():
    model = tiny_model()
    lengths = torch.tensor([9])
    with torch.no_grad():
        out = model(
            torch.randint(0, 16, (1, 12)), lengths, condition_for(model, 1), attention="bidirectional", keep_probs=True
        )
    for probs in out.attention:
        assert float(probs[0, :, 1, 1 + 5 : 1 + 9].sum()) > 0  # position 0 sees later real tokens
        assert float(probs[0, :, :, 1 + 9 :].abs().max()) == 0.0


def test_causal_logits_do_not_depend_on_later_inputs_and_bidirectional_do():
    model = tiny_model()
    lengths = torch.tensor([10])
    cond = condition_for(model, 1)
    a = torch.randint(0, 16, (1, 10))
    b = a.clone()
    b[0, 6:] = (b[0, 6:] + 3) % 16
    causal_a = model(a, lengths, cond, attention="causal").logits
    causal_b = model(b, lengths, cond, attention="causal").logits
    assert torch.equal(causal_a[0, :6], causal_b[0, :6])
    assert not torch.allclose(causal_a[0, 6:], causal_b[0, 6:])
    bi_a = model(a, lengths, cond, attention="bidirectional").logits
    bi_b = model(b, lengths, cond, attention="bidirectional").logits
    assert not torch.allclose(bi_a[0, :6], bi_b[0, :6])


def test_padding_content_never_matters_and_default_modes_follow_the_config():
    model = tiny_model(inference_attention="causal")
    lengths = torch.tensor([5, 12])
    cond = condition_for(model, 2)
    a = torch.randint(0, 16, (2, 12))
    b = a.clone()
    b[0, 5:] = 17  # PAD / junk after the length
    assert torch.allclose(model(a, lengths, cond).logits[0, :5], model(b, lengths, cond).logits[0, :5], atol=1e-6)
    mask = attention_mask(lengths, 12, 1, "causal")
    assert mask.shape == (2, 13, 13) and bool(mask[:, :, 0].all())
    assert torch.equal(model(a, lengths, cond).logits, model(a, lengths, cond, attention="causal").logits)


def test_mask_counts_follow_the_cosine_schedule_with_at_least_one():
    lengths = torch.tensor([49, 49, 49, 10, 1])
    t = torch.tensor([0.0, 0.5, 1.0, 0.999, 0.3])
    counts = mask_counts(lengths, t)
    assert counts.tolist() == [49, round(49 * math.cos(math.pi / 4)), 1, 1, 1]
    positions = choose_masked_positions(lengths, counts, 49, torch.Generator().manual_seed(0))
    assert positions.sum(1).tolist() == counts.tolist()
    assert not bool(positions[3, 10:].any()) and not bool(positions[4, 1:].any())


def test_corruption_proportions_and_padding():
    config = tiny_config(num_codes=512, max_tokens=49)
    generator = torch.Generator().manual_seed(0)
    codes = torch.randint(0, 512, (4000, 49), generator=generator)
    lengths = torch.randint(10, 50, (4000,), generator=generator)
    corruption = corrupt_codes(codes, lengths, config, generator)
    real = torch.arange(49)[None] < lengths[:, None]
    masked = corruption.masked
    assert not bool((masked & ~real).any()) and bool((masked.sum(1) >= 1).all())
    # fraction masked averages E[cos(pi t / 2)] = 2 / pi over t ~ U(0, 1)
    fraction = (masked.sum(1).float() / lengths.float()).mean()
    assert abs(float(fraction) - 2 / math.pi) < 0.02
    n = masked.sum()
    by_mask = float(corruption.replaced_by_mask.sum() / n)
    by_random = float(corruption.replaced_by_random.sum() / n)
    assert abs(by_mask - 0.8) < 0.01 and abs(by_random - 0.1) < 0.01
    inputs = corruption.inputs
    assert bool((inputs[corruption.replaced_by_mask] == config.mask_id).all())
    kept = masked & ~corruption.replaced_by_mask & ~corruption.replaced_by_random
    assert torch.equal(inputs[kept], codes[kept]) and abs(float(kept.sum() / n) - 0.1) < 0.01
    assert torch.equal(inputs[real & ~masked], codes[real & ~masked])
    assert bool((inputs[~real] == config.pad_id).all())
    assert int(inputs[corruption.replaced_by_random].max()) < 512


def test_loss_is_cross_entropy_on_masked_real_tokens_only():
    model = tiny_model(condition_dropout=0.0)
    codes = torch.randint(0, 16, (3, 12))
    lengths = torch.tensor([12, 6, 3])
    cond = condition_for(model, 3)
    result = masked_token_loss(model, model.config, codes, lengths, cond, torch.Generator().manual_seed(5))
    # replay the same draws to find the masked positions and recompute the loss by hand
    corruption = corrupt_codes(codes, lengths, model.config, torch.Generator().manual_seed(5))
    logits = model(corruption.inputs, lengths, cond, attention="causal").logits
    log_probs = logits.log_softmax(-1)
    picked = [-log_probs[b, i, codes[b, i]] for b, i in corruption.masked.nonzero().tolist()]
    assert torch.allclose(result.loss, torch.stack(picked).mean(), atol=1e-5)
    assert int(result.masked_tokens) == len(picked)


def test_condition_dropout_uses_the_null_condition():
    model = tiny_model()
    tokens = torch.randint(0, 16, (2, 8))
    lengths = torch.tensor([8, 8])
    cond = condition_for(model, 2)
    dropped = model(tokens, lengths, cond, torch.tensor([True, True])).logits
    other = model(tokens, lengths, condition_for(model, 2, seed=9), torch.tensor([True, True])).logits
    assert torch.equal(dropped, other)  # the condition is ignored when dropped
    assert not torch.allclose(model(tokens, lengths, cond).logits, dropped)


def test_text_token_states_follow_the_query_condition_in_order_and_zero_rows_are_padding():
    model = tiny_model(text_tokens=3)
    config = model.config
    assert config.prefix_length == 1 + 3
    torch.manual_seed(2)
    queries, words = torch.randn(2, config.num_queries, 8), torch.randn(2, 3, 8)
    words[1, 2] = 0.0  # the second caption is one token shorter
    prepared = model.prepare_condition(torch.cat([queries, words], dim=1))
    assert torch.allclose(prepared[:, 0], queries.mean(dim=1))
    assert torch.equal(prepared[:, 1:], words)  # passed through as they are
    tokens, lengths = torch.randint(0, 16, (2, 8)), torch.tensor([8, 8])
    with torch.no_grad():
        logits = model(tokens, lengths, prepared).logits
        swapped = prepared.clone()
        swapped[:, [1, 2]] = prepared[:, [2, 1]]
        # the words' order reaches the logits
        assert not torch.allclose(model(tokens, lengths, swapped).logits, logits)
        # a zero row is the learned padding vector, whatever the text projection would make of it
        model.text_padding.data.normal_()
        repadded = model(tokens, lengths, prepared).logits
    assert torch.equal(repadded[0], logits[0]) and not torch.allclose(repadded[1], logits[1])
    with pytest.raises(ValueError, match="text_tokens"):
        tiny_config(text_tokens=2, condition_source="bert")


def test_count_rows_follow_the_text_rows_and_absent_counts_are_the_padding_vector():
    model = tiny_model(text_tokens=2, count_tokens=2)
    config = model.config
    assert config.prefix_length == 1 + 2 + 2
    torch.manual_seed(3)
    queries, words = torch.randn(3, config.num_queries, 8), torch.randn(3, 2, 8)
    counts = count_rows([[5.0], [3.0], []], rows=2, width=8)
    assert counts[0, 0, 0] == 1 and torch.allclose(counts[0, 0, 1:3], torch.tensor(count_features(5.0)))
    assert not bool(counts[0, 1].any()) and not bool(counts[2].any())
    prepared = model.prepare_condition(torch.cat([queries, words, counts], dim=1))
    assert torch.equal(prepared[:, 3:], counts)  # passed through as they are
    tokens, lengths = torch.randint(0, 16, (1, 8)).repeat(3, 1), torch.tensor([8, 8, 8])
    prepared[1:, :3] = prepared[0, :3]  # the same words, three counts: 5, 3, none
    with torch.no_grad():
        logits = model(tokens, lengths, prepared).logits
        assert not torch.allclose(logits[0], logits[1]) and not torch.allclose(logits[1], logits[2])
        model.count_padding.data.normal_()  # an absent count is the learned padding vector
        repadded = model(tokens, lengths, prepared).logits
    assert not torch.allclose(repadded[2], logits[2])
    assert "count_projection.0.weight" not in tiny_model().state_dict()  # the paper's model keeps its parameters
    with pytest.raises(ValueError, match="count_tokens"):
        tiny_config(count_tokens=-1)
    with pytest.raises(ValueError, match="count_tokens"):
        tiny_config(count_tokens=1, condition_dim=2)


def test_positions_from_end_tell_a_causal_model_the_clip_length():
    tokens = torch.randint(0, 16, (1, 12)).repeat(2, 1)
    lengths = torch.tensor([12, 8])  # the same first 8 codes in a longer and a shorter clip
    for positions_from_end in (False, True):
        model = tiny_model(positions_from_end=positions_from_end)
        cond = condition_for(model, 1).repeat(2, 1, 1)
        logits = model(tokens, lengths, cond, attention="causal").logits
        same = torch.allclose(logits[0, :8], logits[1, :8], atol=1e-6)
        # only the model with the distance to the end can tell the two clips apart
        assert same != positions_from_end
    state = tiny_model(positions_from_end=False).state_dict()
    assert "end_position_embedding" not in state  # the paper's model keeps its parameters
    assert tiny_model(positions_from_end=True).end_position_embedding.shape == (1, 12, 32)


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
@pytest.mark.parametrize("guidance", [0.0, 2.5])
@pytest.mark.parametrize("positions_from_end", [False, True])
def test_the_cached_prefix_gives_the_full_sequence_logits(attention, guidance, positions_from_end):
    model = tiny_model(text_tokens=3, positions_from_end=positions_from_end, count_tokens=2)
    torch.manual_seed(4)
    raw = torch.cat([torch.randn(3, model.config.num_queries + 3, 8), count_rows([[2.0], [], [4.0, 7.0]], 2, 8)], 1)
    condition = model.prepare_condition(raw)
    condition[2, -3] = 0.0  # a shorter caption
    tokens, lengths = torch.randint(0, 17, (3, 10)), torch.tensor([10, 6, 1])
    with torch.no_grad():
        full = model.guided(tokens, lengths, condition, guidance, attention)
        cached = model.guided_after_prefix(
            tokens, lengths, model.prefix_cache(condition, guidance), guidance, attention
        )
    real = torch.arange(10)[None] < lengths[:, None]
    assert torch.allclose(cached[real], full[real], atol=1e-5)
    # only the wanted rows, in the order of logits[wanted], with the mask built once beforehand
    wanted = real & (torch.rand(3, 10, generator=torch.Generator().manual_seed(1)) < 0.5)
    wanted[0, 0] = True
    mask = model.mask_after_prefix(lengths, 10, guidance, attention)
    with torch.no_grad():
        rows = model.guided_after_prefix(
            tokens, lengths, model.prefix_cache(condition, guidance), guidance, attention, wanted, mask
        )
    assert rows.shape == (int(wanted.sum()), model.config.num_codes)
    assert torch.allclose(rows, full[wanted], atol=1e-5)


def test_guidance_formula():
    c, u = torch.randn(2, 3, 5), torch.randn(2, 3, 5)
    assert torch.equal(guided_logits(c, u, 0.0), c)
    assert torch.allclose(guided_logits(c, u, 4.0), 5 * c - 4 * u)
    model = tiny_model()
    tokens, lengths, cond = torch.randint(0, 16, (2, 6)), torch.tensor([6, 4]), condition_for(model, 2)
    conditional = model(tokens, lengths, cond, attention="bidirectional").logits
    unconditional = model(tokens, lengths, cond, torch.tensor([True, True]), attention="bidirectional").logits
    assert torch.allclose(model.guided(tokens, lengths, cond, 0.0, "bidirectional"), conditional)
    assert torch.allclose(
        model.guided(tokens, lengths, cond, 3.0, "bidirectional"), 4 * conditional - 3 * unconditional, atol=1e-5
    )


def test_top_k_filter_keeps_k():
    logits = torch.randn(4, 100)
    kept = torch.isfinite(top_k_filter(logits, 10))
    assert kept.sum(-1).tolist() == [10] * 4
    assert torch.equal(kept, logits >= logits.topk(10, -1).values[:, -1:])


@pytest.mark.parametrize("k", [1, 5, 40])
def test_top_k_noisy_argmax_is_the_argmax_of_the_filtered_logits(k):
    generator = torch.Generator().manual_seed(k)
    logits = torch.randn(500, 40, generator=generator) * 2
    logits[:50, :20] = logits[:50, :1]  # ties at the threshold
    noise = -torch.log(-torch.log(torch.rand(500, 40, generator=generator)))
    expected = (top_k_filter(logits, k) + noise).argmax(-1)
    assert torch.equal(top_k_noisy_argmax(logits, noise, k), expected)
    if k < 40:  # the fallback rows were exercised: the unfiltered argmax lies outside the top k for some
        unfiltered = (logits + noise).argmax(-1)
        assert bool((unfiltered != expected).any())
    assert top_k_noisy_argmax(logits[:0], noise[:0], k).shape == (0,)


@pytest.mark.parametrize("attention", ["bidirectional", "causal"])
def test_generation_lengths_codes_determinism_and_batch_invariance(attention):
    model = tiny_model()
    cond = condition_for(model, 3)
    lengths = torch.tensor([12, 5, 9])
    seeds = [11, 12, 13]
    codes = model.generate(cond, lengths, make_generators(seeds), attention=attention)
    assert codes.shape == (3, 12)
    for row, length in enumerate(lengths.tolist()):
        assert bool((codes[row, :length] >= 0).all()) and bool((codes[row, :length] < 16).all())
        assert bool((codes[row, length:] == -1).all())
    again = model.generate(cond, lengths, make_generators(seeds), attention=attention)
    assert torch.equal(codes, again)
    for row in range(3):
        alone = model.generate(
            cond[row : row + 1], lengths[row : row + 1], make_generators([seeds[row]]), attention=attention
        )
        assert torch.equal(alone[0], codes[row, : lengths[row]])
    different = model.generate(cond, lengths, make_generators([1, 2, 3]), attention=attention)
    assert not torch.equal(different, codes)


def test_inpainting_keeps_the_given_tokens_exactly():
    model = tiny_model()
    cond = condition_for(model, 3)
    lengths = torch.tensor([12, 12, 10])
    given = torch.randint(0, 16, (3, 12))
    keep = torch.stack(
        [
            inpainting_mask([(0, 16)], 12),  # prefix: frames 0..15 -> tokens 0..3
            inpainting_mask([(32, 48)], 12),  # suffix
            inpainting_mask([(0, 8), (32, 40)], 12),  # both ends given: in-between
        ]
    )
    assert keep[0].tolist() == [True] * 4 + [False] * 8 and keep[1, 8:].all() and not keep[1, :8].any()
    codes = model.generate(cond, lengths, make_generators([0, 1, 2]), keep=keep, keep_codes=given)
    real = torch.arange(12)[None] < lengths[:, None]
    assert torch.equal(codes[keep & real], given[keep & real])
    assert bool((codes[real] >= 0).all())
    assert inpainting_mask([(2, 10)], 12).tolist()[:3] == [False, True, False]  # partial tokens not kept


def test_bad_inputs_raise_clear_errors():
    model = tiny_model()
    cond = condition_for(model, 1)
    with pytest.raises(ValueError, match="lengths"):
        model.generate(cond, torch.tensor([13]), make_generators([0]))
    with pytest.raises(ValueError, match="generator"):
        model.generate(cond, torch.tensor([3]), make_generators([0, 1]))
    with pytest.raises(ValueError, match="condition_mode"):
        tiny_config(condition_mode="cls")
    with pytest.raises(ValueError, match="attention"):
        model(torch.zeros(1, 3, dtype=torch.long), torch.tensor([3]), cond, attention="sideways")
