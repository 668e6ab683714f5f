"""Each LaMP attention mask does what it claims, checked on attention probabilities and outputs."""

from __future__ import annotations

import pytest
import torch

from backend.models.lamp import (
    FrozenMotionEncoder,
    LampConfig,
    LampModel,
    contrastive_mask,
    matching_mask,
    motion_generation_mask,
    text_generation_mask,
)
from tests.lamp_helpers import make_tiny_bert, make_tiny_vqvae

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


TEXTS = ["a man walks forward", "a person jumps and then turns around slowly", "kicks", "a woman sits down"]
Q = 6


@pytest.fixture(scope="module")
def bert_folder(tmp_path_factory):
    return make_tiny_bert(tmp_path_factory.mktemp("bert"))


@pytest.fixture(scope="module")
def model(bert_folder):
    torch.manual_seed(0)
    config = LampConfig(bert_path=str(bert_folder), num_queries=Q, code_dim=16, num_codes=32, embed_dim=16)
    return LampModel.from_bert(config).eval()


@pytest.fixture(scope="module")
def motion(model):
    """Frozen-VQ features of clips of different lengths (the shortest heavily padded)."""
    encoder = FrozenMotionEncoder(make_tiny_vqvae())
    torch.manual_seed(1)
    return encoder(torch.randn(4, 40, 263), torch.tensor([40, 13, 25, 4]))


def _probs(model, mask, ids=None, context=None, context_mask=None, use_dec=False):
    return model.forward_stream(mask, ids, context, context_mask, use_dec=use_dec, keep_probs=True)


def test_mask_shapes_and_blocks():
    text = torch.tensor([[True, True, True, False], [True, True, False, False]])
    c = contrastive_mask(text, 2)
    assert c.shape == (2, 6, 6) and c.dtype == torch.bool
    assert not c[:, :2, 2:].any() and not c[:, 2:, :2].any()
    g = text_generation_mask(text, 2)
    assert g[:, 2:, :2].all() and not g[:, :2, 2:].any()
    assert not g[0, 2, 3] and g[0, 3, 2]  # token 0 does not see token 1; token 1 sees token 0
    m = matching_mask(text, 2)
    assert m[0, :, :5].all() and not m[0, :, 5].any() and not m[1, :, 4:].any()
    causal = motion_generation_mask(1, 3)[0]
    assert causal.tolist() == [[True, False, False], [True, True, False], [True, True, True]]


def test_contrastive_pass_queries_and_text_cannot_see_each_other(model, motion):
    ids, text_mask = model.tokenize(TEXTS)
    context = model._motion_context(motion.features)
    motion_mask = torch.arange(motion.features.shape[1])[None] < motion.lengths[:, None]
    out = _probs(model, contrastive_mask(text_mask, Q), ids, context, motion_mask)
    for probs in out.self_attention:  # (B, heads, L, L)
        assert torch.all(probs[:, :, :Q, Q:] == 0)  # query -> text
        assert torch.all(probs[:, :, Q:, :Q] == 0)  # text -> query
        pad = ~text_mask[:, None, None, :].expand(-1, probs.shape[1], probs.shape[2], -1)
        assert torch.all(probs[:, :, :, Q:][pad] == 0)  # nobody attends to padding
        assert torch.allclose(probs.sum(-1), torch.ones(()))
    # The joint pass equals the two single-stream passes used at inference.
    text_emb, text_hidden = model.text_features(ids, text_mask)
    assert torch.allclose(out.text, text_hidden, atol=1e-5)
    query_only = model.motion_features(motion.features, motion.lengths).queries
    projected = torch.nn.functional.normalize(model.query_projection(out.queries), dim=-1)
    assert torch.allclose(projected, query_only, atol=1e-5)
    # Changing the text changes nothing for the queries.
    other = model.tokenize(list(reversed(TEXTS)))
    out2 = model.forward_stream(contrastive_mask(other[1], Q), other[0], context, motion_mask)
    assert torch.allclose(out.queries, out2.queries, atol=1e-6)


def test_text_generation_text_cannot_see_later_text(model, motion):
    ids, text_mask = model.tokenize(TEXTS)
    context = model._motion_context(motion.features)
    motion_mask = torch.arange(motion.features.shape[1])[None] < motion.lengths[:, None]
    out = _probs(model, text_generation_mask(text_mask, Q), ids, context, motion_mask, use_dec=True)
    t = ids.shape[1]
    later = torch.triu(torch.ones(t, t, dtype=torch.bool), diagonal=1)
    for probs in out.self_attention:
        assert torch.all(probs[:, :, Q:, Q:][:, :, later] == 0)
        assert torch.all(probs[:, :, :Q, Q:] == 0)  # queries see only queries
        assert torch.all(probs[:, :, Q:, :Q].sum(-1) > 0)  # text sees the queries
    # Behaviour: changing the last real token of row 1 leaves every earlier position unchanged.
    last = int(text_mask[1].sum()) - 2  # the token before [SEP]
    changed = ids.clone()
    changed[1, last] = (changed[1, last] + 7) % len(model.tokenizer)
    out2 = model.forward_stream(text_generation_mask(text_mask, Q), changed, context, motion_mask, use_dec=True)
    assert torch.allclose(out.text[1, :last], out2.text[1, :last], atol=1e-5)
    assert not torch.allclose(out.text[1, last], out2.text[1, last], atol=1e-4)


def test_text_generation_starts_with_dec(model, motion):
    ids, text_mask = model.tokenize(TEXTS[:1])
    context = model._motion_context(motion.features[:1])
    mask = text_generation_mask(text_mask, Q)
    with_dec = model.forward_stream(mask, ids, context, use_dec=True).text
    with_cls = model.forward_stream(mask, ids, context, use_dec=False).text
    assert torch.allclose(with_dec, with_cls, atol=1e-6)  # [DEC] starts as a copy of [CLS]
    with torch.no_grad():
        saved = model.dec_embedding.clone()
        model.dec_embedding.add_(torch.randn_like(saved))  # not a constant: LayerNorm would remove it
        moved = model.forward_stream(mask, ids, context, use_dec=True).text
        model.dec_embedding.copy_(saved)
    assert not torch.allclose(moved, with_cls, atol=1e-4)


def test_matching_pass_is_bidirectional(model, motion):
    ids, text_mask = model.tokenize(TEXTS)
    context = model._motion_context(motion.features)
    motion_mask = torch.arange(motion.features.shape[1])[None] < motion.lengths[:, None]
    out = _probs(model, matching_mask(text_mask, Q), ids, context, motion_mask)
    for probs in out.self_attention:
        assert torch.all(probs[:, :, :Q, Q:].sum(-1) > 0)  # queries see text
        assert torch.all(probs[:, :, Q:, :Q].sum(-1) > 0)  # text sees queries
        pad = ~text_mask[:, None, None, :].expand(-1, probs.shape[1], probs.shape[2], -1)
        assert torch.all(probs[:, :, :, Q:][pad] == 0)


def test_motion_generation_query_cannot_see_later_queries(model):
    ids, text_mask = model.tokenize(TEXTS)
    _, text_hidden = model.text_features(ids, text_mask)
    out = model._motion_generation_queries(text_hidden, text_mask, keep_probs=True)
    later = torch.triu(torch.ones(Q, Q, dtype=torch.bool), diagonal=1)
    for probs in out.self_attention:
        assert torch.all(probs[:, :, later] == 0)
        assert torch.all(probs[:, :, ~later] > 0)
    crossed = [p for p in out.cross_attention if p is not None]
    assert len(crossed) == 2  # 4 layers, cross-attention in every second one
    for probs in crossed:  # queries attend to the text, never to its padding
        pad = ~text_mask[:, None, None, :].expand_as(probs)
        assert torch.all(probs[pad] == 0) and torch.all(probs.sum(-1) > 0.999)
    # Behaviour: perturbing the last query token moves only the last query's output.
    with torch.no_grad():
        saved = model.query_tokens.clone()
        model.query_tokens[:, -1] += torch.randn_like(saved[:, -1])
        moved = model._motion_generation_queries(text_hidden, text_mask).queries
        model.query_tokens.copy_(saved)
    assert torch.allclose(moved[:, :-1], out.queries[:, :-1], atol=1e-5)
    assert not torch.allclose(moved[:, -1], out.queries[:, -1], atol=1e-4)


def test_padded_motion_receives_zero_cross_attention(model, motion):
    features, lengths = motion.features, motion.lengths
    context = model._motion_context(features)
    motion_mask = torch.arange(features.shape[1])[None] < lengths[:, None]
    batch = features.shape[0]
    out = model.forward_stream(
        torch.ones(batch, Q, Q, dtype=torch.bool), context=context, context_mask=motion_mask, keep_probs=True
    )
    crossed = [p for p in out.cross_attention if p is not None]
    assert crossed
    for probs in crossed:  # (B, heads, Q, N)
        pad = ~motion_mask[:, None, None, :].expand_as(probs)
        assert torch.all(probs[pad] == 0)
        assert torch.allclose(probs.sum(-1), torch.ones(()))
    # Garbage in the padded features changes nothing; a clip alone embeds the same as in a batch.
    noisy = features.clone()
    noisy[~motion_mask] = 1e3
    a = model.encode_motion(features, lengths)
    b = model.encode_motion(noisy, lengths)
    assert torch.allclose(a.queries, b.queries, atol=1e-5)
    short = model.encode_motion(features[3:, : int(lengths[3])], lengths[3:])
    assert torch.allclose(short.queries, a.queries[3:], atol=1e-5)


def test_frozen_encoder_padding_is_exact():
    """A clip padded with garbage frames gives the same VQ features and codes as the clip alone."""
    encoder = FrozenMotionEncoder(make_tiny_vqvae())
    torch.manual_seed(2)
    clip = torch.randn(1, 22, 263)
    alone = encoder(clip, torch.tensor([22]))
    padded = encoder(torch.cat([clip, torch.randn(1, 18, 263) * 5], dim=1), torch.tensor([22]))
    n = int(alone.lengths[0])
    assert n == 6 and int(padded.lengths[0]) == n  # ceil(22 / 4)
    assert torch.allclose(alone.features[:, :n], padded.features[:, :n], atol=1e-5)
    assert torch.equal(alone.codes[:, :n], padded.codes[:, :n])
