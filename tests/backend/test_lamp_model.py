"""LaMP Q-Former: weight loading, the four objectives, hard negatives, temperature, freezing."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from backend.models.lamp import (
    BaselineTextEncoder,
    BertFolderError,
    FrozenMotionEncoder,
    LampConfig,
    LampModel,
    caption_keys,
    load_bert,
    max_over_queries_similarity,
    sample_hard_negatives,
    text_generation_mask,
)
from tests.lamp_helpers import make_tiny_bert, make_tiny_vqvae

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


TEXTS = ["a man walks forward", "a person jumps and then turns around slowly", "kicks", "a woman sits down"]
Q = 6


@pytest.fixture(scope="module")
def bert_folder(tmp_path_factory):
    return make_tiny_bert(tmp_path_factory.mktemp("bert"))


def make_config(bert_folder, **changes) -> LampConfig:
    values = dict(bert_path=str(bert_folder), num_queries=Q, code_dim=16, num_codes=32, embed_dim=16)
    values.update(changes)
    return LampConfig(**values)


@pytest.fixture(scope="module")
def vq():
    return make_tiny_vqvae()


@pytest.fixture(scope="module")
def motion(vq):
    torch.manual_seed(1)
    return FrozenMotionEncoder(make_tiny_vqvae())(torch.randn(4, 40, 263), torch.tensor([40, 13, 25, 4]))


def test_text_stream_reproduces_the_pretrained_bert(bert_folder):
    bert, _ = load_bert(bert_folder)
    model = LampModel.from_bert(make_config(bert_folder)).eval()
    ids, text_mask = model.tokenize(TEXTS)
    expected = bert.eval()(input_ids=ids, attention_mask=text_mask.long()).last_hidden_state
    _, ours = model.text_features(ids, text_mask)
    assert torch.allclose(ours[text_mask], expected[text_mask], atol=1e-5)


def test_layout_query_ffn_copies_and_frozen_word_embeddings(bert_folder):
    model = LampModel.from_bert(make_config(bert_folder))
    assert [layer.cross_attention is not None for layer in model.layers] == [True, False, True, False]
    for layer in model.layers:
        for a, b in zip(layer.text_ffn.parameters(), layer.query_ffn.parameters()):
            assert torch.equal(a, b) and a.data_ptr() != b.data_ptr()  # copies, not shared
    assert not model.word_embeddings.weight.requires_grad
    assert model.position_embeddings.weight.requires_grad
    unfrozen = LampModel.from_bert(make_config(bert_folder, freeze_word_embeddings=False))
    assert unfrozen.word_embeddings.weight.requires_grad


def test_all_four_losses_give_gradients_to_every_trainable_part(bert_folder, motion):
    torch.manual_seed(0)
    model = LampModel.from_bert(make_config(bert_folder)).train()
    ids, text_mask = model.tokenize(TEXTS)
    out = model(ids, text_mask, motion.features, motion.lengths, motion.codes)
    assert set(out.parts) == {"contrastive", "matching", "text_generation", "motion_generation"}
    assert torch.allclose(out.total, sum(out.parts.values()))
    out.total.backward()
    for name, param in model.named_parameters():
        if param.requires_grad:
            assert param.grad is not None and param.grad.abs().sum() > 0, name
    assert model.word_embeddings.weight.grad is None


def test_text_generation_on_the_contrastive_queries_equals_the_full_unilm_pass(bert_folder, motion):
    # eval mode: no dropout, so the contrastive pass's queries are the ones a UniLM pass computes
    model = LampModel.from_bert(make_config(bert_folder)).eval()
    ids, text_mask = model.tokenize(TEXTS)
    args = (ids, text_mask, motion.features, motion.lengths, motion.codes)
    reused = model(*args, objectives=("contrastive", "text_generation")).parts["text_generation"]
    full = model.forward_stream(
        text_generation_mask(text_mask, Q),
        ids,
        model._motion_context(motion.features),
        model._check_motion_mask(motion.features, motion.lengths),
        use_dec=True,
    )
    targets = ids[:, 1:].masked_fill(~text_mask[:, 1:], -100)
    expected = F.cross_entropy(
        model.lm_logits(full.text[:, :-1]).flatten(0, 1),
        targets.flatten(),
        ignore_index=-100,
        label_smoothing=model.config.label_smoothing,
    )
    assert reused.item() == pytest.approx(expected.item(), rel=1e-5)
    # the gradient reaches the queries through their reused keys and values, as through the full pass
    by_reuse = torch.autograd.grad(reused, model.query_tokens)[0]
    by_full = torch.autograd.grad(expected, model.query_tokens)[0]
    assert by_full.abs().sum() > 0 and torch.allclose(by_reuse, by_full, atol=1e-6)
    # without the contrastive pass (or with the reuse off) the loss takes the full pass itself
    alone = model(*args, objectives=("text_generation",)).parts["text_generation"]
    assert alone.item() == pytest.approx(expected.item(), rel=1e-5)
    model.reuse_contrastive_queries = False
    own_pass = model(*args, objectives=("contrastive", "text_generation")).parts["text_generation"]
    assert own_pass.item() == pytest.approx(expected.item(), rel=1e-5)


def test_loss_weights_and_switches(bert_folder, motion):
    ids_mask = None
    for only in ("contrastive", "matching", "text_generation", "motion_generation"):
        weights = {
            f"{name}_weight": 0.0 for name in ("contrastive", "matching", "text_generation", "motion_generation")
        }
        weights[f"{only}_weight"] = 2.0
        model = LampModel.from_bert(make_config(bert_folder, **weights)).train()
        ids_mask = ids_mask or model.tokenize(TEXTS)
        out = model(*ids_mask, motion.features, motion.lengths, motion.codes)
        assert set(out.parts) == {only}
        assert torch.allclose(out.total, 2.0 * out.parts[only])
        out.total.backward()  # every trainable parameter is used (DDP needs it)
        unused = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
        assert not unused, (only, unused)
    with pytest.raises(ValueError, match="enable at least one"):
        make_config(
            bert_folder, contrastive_weight=0, matching_weight=0, text_generation_weight=0, motion_generation_weight=0
        )


def test_matching_warmup_schedules_matching_alone_then_every_objective(bert_folder):
    config = make_config(bert_folder, matching_warmup_steps=3)
    assert [config.objectives_at(step) for step in range(5)] == [("matching",)] * 3 + [config.enabled_losses] * 2
    assert make_config(bert_folder).objectives_at(0) == config.enabled_losses  # 0: the paper's schedule
    with pytest.raises(ValueError, match="matching_warmup_steps must be >= 0"):
        make_config(bert_folder, matching_warmup_steps=-1)
    with pytest.raises(ValueError, match="needs the matching objective"):
        make_config(bert_folder, matching_warmup_steps=3, matching_weight=0)


def test_a_scheduled_subset_trains_only_its_objectives(bert_folder, motion):
    torch.manual_seed(0)
    model = LampModel.from_bert(make_config(bert_folder, matching_weight=3.0)).eval()  # eval: no dropout
    ids, text_mask = model.tokenize(TEXTS)
    args = (ids, text_mask, motion.features, motion.lengths, motion.codes)
    torch.manual_seed(5)
    full = model(*args)
    torch.manual_seed(5)  # the same hard negatives
    alone = model(*args, objectives=("matching",))
    assert set(alone.parts) == {"matching"}
    assert torch.equal(alone.parts["matching"], full.parts["matching"])
    assert torch.allclose(alone.total, 3.0 * alone.parts["matching"])
    alone.total.backward()
    heads = {
        "text_projection",
        "query_projection",
        "log_temperature",
        "lm_transform",
        "lm_bias",
        "dec_embedding",
        "code_head",
    }
    for name, param in model.named_parameters():
        if param.requires_grad:  # the idle heads stay as they are (under DDP: a zero gradient, see its test)
            assert (param.grad is None) == (name.split(".")[0] in heads), name
    assert model.matching_head.weight.grad.abs().sum() > 0
    assert model.query_tokens.grad.abs().sum() > 0
    for bad in ((), ("nonsense",)):
        with pytest.raises(ValueError, match="subset of the enabled"):
            model(*args, objectives=bad)
    switched_off = LampModel.from_bert(make_config(bert_folder, text_generation_weight=0))
    with pytest.raises(ValueError, match="subset of the enabled"):
        switched_off(*args, objectives=("text_generation",))


def test_temperature_is_exponentiated_and_contrastive_loss_matches_definition(bert_folder, motion):
    model = LampModel.from_bert(
        make_config(bert_folder, matching_weight=0, text_generation_weight=0, motion_generation_weight=0)
    ).eval()
    with torch.no_grad():
        model.log_temperature.fill_(math.log(0.2))
        for module in model.modules():  # a random BERT maps every input alike: spread the features
            if isinstance(module, torch.nn.Linear):
                module.weight.mul_(8.0)
    assert model.temperature.item() == pytest.approx(0.2)
    ids, text_mask = model.tokenize(TEXTS)
    loss = model(ids, text_mask, motion.features, motion.lengths).parts["contrastive"]
    text = model.encode_text(TEXTS)
    queries = model.encode_motion(motion.features, motion.lengths).queries
    sim = max_over_queries_similarity(text, queries)  # (texts, motions)
    target = torch.arange(len(TEXTS))
    expected = (
        F.cross_entropy(sim / 0.2, target, label_smoothing=0.1)
        + F.cross_entropy(sim.t() / 0.2, target, label_smoothing=0.1)
    ) / 2
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert sim.std() > 0.02
    # The same with the un-exponentiated log (the official code's bug) would differ.
    wrong = (
        F.cross_entropy(sim / math.log(0.2), target, label_smoothing=0.1)
        + F.cross_entropy(sim.t() / math.log(0.2), target, label_smoothing=0.1)
    ) / 2
    assert abs(loss.item() - wrong.item()) > 1e-3


def test_pooled_contrastive_term_scores_the_pooled_embedding_and_is_off_by_default(bert_folder, motion):
    only_contrastive = dict(matching_weight=0, text_generation_weight=0, motion_generation_weight=0)
    assert LampConfig().pooled_contrastive_weight == 0.0  # the paper's objective unless a preset asks
    torch.manual_seed(0)
    model = LampModel.from_bert(make_config(bert_folder, pooled_contrastive_weight=0.5, **only_contrastive)).eval()
    with torch.no_grad():
        model.log_temperature.fill_(math.log(0.2))
        for module in model.modules():  # spread the random BERT's features, as above
            if isinstance(module, torch.nn.Linear):
                module.weight.mul_(8.0)
    ids, text_mask = model.tokenize(TEXTS)
    out = model(ids, text_mask, motion.features, motion.lengths)
    text = model.encode_text(TEXTS)
    pooled = model.encode_motion(motion.features, motion.lengths).pooled
    sim = text @ pooled.t()
    target = torch.arange(len(TEXTS))
    expected = (
        F.cross_entropy(sim / 0.2, target, label_smoothing=0.1)
        + F.cross_entropy(sim.t() / 0.2, target, label_smoothing=0.1)
    ) / 2
    assert out.parts["pooled_contrastive"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert out.total.item() == pytest.approx(out.parts["contrastive"].item() + 0.5 * expected.item(), rel=1e-5)
    # It differs from the max-over-queries loss, so it trains something that loss does not.
    assert abs(out.parts["pooled_contrastive"].item() - out.parts["contrastive"].item()) > 1e-3

    plain = LampModel.from_bert(make_config(bert_folder, **only_contrastive)).eval()
    assert "pooled_contrastive" not in plain(ids, text_mask, motion.features, motion.lengths).parts
    with pytest.raises(ValueError, match="pooled_contrastive_weight"):
        make_config(bert_folder, pooled_contrastive_weight=-1.0)


def test_identical_captions_and_shared_keys_count_as_positives(bert_folder, motion):
    model = LampModel.from_bert(
        make_config(bert_folder, matching_weight=0, text_generation_weight=0, motion_generation_weight=0)
    ).eval()
    texts = ["a man walks forward", "a man walks forward", "kicks", "a woman sits down"]
    ids, text_mask = model.tokenize(texts)
    keys = caption_keys(ids, text_mask)
    assert keys[0] == keys[1] and len(set(keys.tolist())) == 3
    loss = model(ids, text_mask, motion.features, motion.lengths).parts["contrastive"]
    sim = max_over_queries_similarity(
        model.encode_text(texts), model.encode_motion(motion.features, motion.lengths).queries
    )
    positives = torch.eye(4)
    positives[0, 1] = positives[1, 0] = 1
    targets = 0.9 * positives / positives.sum(1, keepdim=True) + 0.1 / 4
    logits = sim / model.temperature
    expected = (
        -(targets * logits.log_softmax(1)).sum(1).mean() - (targets * logits.t().log_softmax(1)).sum(1).mean()
    ) / 2
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_hard_negatives_never_pick_the_positive_or_an_excluded_pair():
    generator = torch.Generator().manual_seed(0)
    batch = 8
    similarity = torch.randn(batch, batch) + 20 * torch.eye(batch)  # positives dominate the softmax
    keys = torch.tensor([0, 0, 1, 2, 3, 3, 3, 4])
    excluded = keys[:, None] == keys[None, :]
    for _ in range(200):
        picks, valid = sample_hard_negatives(similarity, excluded, generator)
        assert valid.all()
        assert not excluded[torch.arange(batch), picks].any()
    # A row whose every candidate is excluded is reported invalid, never forced onto a positive.
    picks, valid = sample_hard_negatives(similarity, torch.ones(batch, batch, dtype=torch.bool), generator)
    assert not valid.any()


def test_hard_negatives_follow_the_similarity():
    generator = torch.Generator().manual_seed(0)
    similarity = torch.tensor([[0.0, 5.0, 0.0, 0.0]])
    excluded = torch.tensor([[True, False, False, False]])
    picks = torch.stack([sample_hard_negatives(similarity, excluded, generator)[0] for _ in range(300)])
    assert (picks == 1).float().mean() > 0.9  # the hardest negative dominates


def test_matching_excludes_same_key_pairs(bert_folder, motion, monkeypatch):
    import backend.models.lamp as lamp

    seen = []
    original = lamp.sample_hard_negatives

    def spy(similarity, excluded, generator=None):
        seen.append(excluded.clone())
        return original(similarity, excluded, generator)

    monkeypatch.setattr(lamp, "sample_hard_negatives", spy)
    model = LampModel.from_bert(make_config(bert_folder)).train()
    ids, text_mask = model.tokenize(TEXTS)
    keys = torch.tensor([7, 7, 8, 9])
    out = model(ids, text_mask, motion.features, motion.lengths, motion.codes, keys=keys)
    assert len(seen) == 2
    for excluded in seen:
        assert excluded.diagonal().all() and excluded[0, 1] and excluded[1, 0] and not excluded[0, 2]
    assert torch.isfinite(out.parts["matching"])


def test_motion_generation_loss_covers_only_real_tokens(bert_folder, motion):
    model = LampModel.from_bert(
        make_config(bert_folder, contrastive_weight=0, matching_weight=0, text_generation_weight=0)
    ).eval()
    ids, text_mask = model.tokenize(TEXTS)
    loss = model(ids, text_mask, motion.features, motion.lengths, motion.codes).parts["motion_generation"]
    garbage = motion.codes.clone()
    real = torch.arange(garbage.shape[1])[None] < motion.lengths[:, None]
    garbage[~real] = 5
    assert torch.equal(model(ids, text_mask, motion.features, motion.lengths, garbage).parts["motion_generation"], loss)
    # Query i predicts code i from the text alone (clips longer than Q tokens: the first Q codes).
    logits = model.code_head(model.text_condition(TEXTS))
    n = min(Q, garbage.shape[1])
    expected = F.cross_entropy(logits[:, :n][real[:, :n]], motion.codes[:, :n][real[:, :n]])
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert model.text_condition(TEXTS).shape == (4, Q, model.bert_config.hidden_size)


def test_frozen_vq_encoder_equals_its_source_and_never_changes(bert_folder, vq):
    source = {k: v.clone() for k, v in vq.state_dict().items()}
    encoder = FrozenMotionEncoder(vq)
    model = LampModel.from_bert(make_config(bert_folder))
    encoder.train()
    model.train()
    assert not encoder.vqvae.training
    params = [p for p in list(model.parameters()) + list(encoder.parameters()) if p.requires_grad]
    assert all(not p.requires_grad for p in encoder.parameters())
    optimizer = torch.optim.AdamW(params, lr=1e-2)
    torch.manual_seed(3)
    ids, text_mask = model.tokenize(TEXTS)
    for _ in range(2):
        tokens = encoder(torch.randn(4, 24, 263), torch.tensor([24, 20, 9, 16]))
        assert not tokens.features.requires_grad
        optimizer.zero_grad()
        model(ids, text_mask, tokens.features, tokens.lengths, tokens.codes).total.backward()
        optimizer.step()
    for name, value in encoder.vqvae.state_dict().items():
        assert torch.equal(value, source[name]), name


def test_bundle_state_round_trip_references_word_embeddings(bert_folder, motion):
    torch.manual_seed(0)
    model = LampModel.from_bert(make_config(bert_folder)).eval()
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.01)  # as if trained
    state = model.bundle_state_dict()
    assert "word_embeddings.weight" not in state
    torch.manual_seed(123)
    restored = LampModel.from_bert(make_config(bert_folder)).eval()
    restored.load_bundle_state_dict(state)
    assert torch.allclose(restored.encode_text(TEXTS), model.encode_text(TEXTS), atol=1e-6)
    a = model.encode_motion(motion.features, motion.lengths).pooled
    assert torch.allclose(restored.encode_motion(motion.features, motion.lengths).pooled, a, atol=1e-6)
    with pytest.raises(ValueError, match="missing"):
        restored.load_bundle_state_dict({k: v for k, v in state.items() if k != "lm_bias"})


def test_encoders_are_normalised(bert_folder, motion):
    model = LampModel.from_bert(make_config(bert_folder)).eval()
    text = model.encode_text(TEXTS)
    emb = model.encode_motion(motion.features, motion.lengths)
    assert text.shape == (4, 16) and emb.pooled.shape == (4, 16) and emb.queries.shape == (4, Q, 16)
    for x in (text, emb.pooled, emb.queries):
        assert torch.allclose(x.norm(dim=-1), torch.ones(()), atol=1e-5)
    with pytest.raises(ValueError, match="lengths"):
        model.encode_motion(motion.features, torch.tensor([0, 1, 1, 1]))
    with pytest.raises(TypeError):
        model.encode_text("not a list")


def test_bad_bert_folders_give_clear_errors(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(BertFolderError, match=str(missing)):
        LampModel.from_bert(LampConfig(bert_path=str(missing)))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BertFolderError, match="config.json"):
        load_bert(empty)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    (broken / "model.safetensors").write_bytes(b"nonsense")
    with pytest.raises(BertFolderError, match=str(broken)):
        load_bert(broken)


def test_baseline_text_encoder_is_frozen_mean_pooled_bert(bert_folder):
    baseline = BaselineTextEncoder(bert_folder).train()
    assert not baseline.bert.training
    assert all(not p.requires_grad for p in baseline.parameters())
    bert, tokenizer = load_bert(bert_folder)
    encoded = tokenizer(TEXTS[1:2], return_tensors="pt")
    hidden = bert.eval()(**encoded).last_hidden_state[0]
    expected = F.normalize(hidden.mean(0), dim=-1)
    batch = baseline.encode_text(TEXTS)  # padded batch: the mean must ignore the padding
    assert torch.allclose(batch[1], expected, atol=1e-5)


def test_num_layers_and_mean_pooling(bert_folder):
    model = LampModel.from_bert(make_config(bert_folder, num_layers=2, text_pooling="mean")).eval()
    assert [layer.cross_attention is not None for layer in model.layers] == [True, False]
    alone = model.encode_text(TEXTS[2:3])
    batched = model.encode_text(TEXTS)  # TEXTS[2] is the shortest: padded in the batch
    assert torch.allclose(alone[0], batched[2], atol=1e-5)
    with pytest.raises(ValueError, match="num_layers"):
        LampModel.from_bert(make_config(bert_folder, num_layers=9))
    with pytest.raises(ValueError, match="text_pooling"):
        make_config(bert_folder, text_pooling="max")


def test_query_outputs_are_what_motion_features_project_and_ignore_padding(bert_folder, motion):
    model = LampModel.from_bert(make_config(bert_folder)).eval()
    with torch.no_grad():
        hidden = model.query_outputs(motion.features, motion.lengths)
        emb = model.encode_motion(motion.features, motion.lengths)
        assert hidden.shape == (4, Q, model.bert_config.hidden_size)
        # unnormalised hidden states, before the contrastive projection
        assert not torch.allclose(hidden.norm(dim=-1), torch.ones(()), atol=1e-2)
        projected = F.normalize(model.query_projection(hidden), dim=-1)
        assert torch.allclose(projected, emb.queries, atol=1e-6)
        # clip 1 has 13 frames -> a few tokens: what lies past its length must not matter
        changed = motion.features.clone()
        cut = int(motion.lengths[1])
        changed[1, cut:] = torch.randn_like(changed[1, cut:]) * 10
        again = model.query_outputs(changed, motion.lengths)
        assert torch.allclose(again[1], hidden[1], atol=1e-5)
        changed[1, :cut] += torch.randn_like(changed[1, :cut])  # ...while the real tokens do
        assert not torch.allclose(model.query_outputs(changed, motion.lengths)[1], hidden[1], atol=1e-3)
    with pytest.raises(ValueError, match="lengths"):
        model.query_outputs(motion.features, motion.lengths[:2])


def test_dropout_is_the_berts_unless_the_config_sets_it(bert_folder, motion):
    bert, _ = load_bert(bert_folder)

    def ps(model):
        return {m.p for m in model.modules() if isinstance(m, torch.nn.Dropout)}

    assert bert.config.hidden_dropout_prob > 0
    assert ps(LampModel.from_bert(make_config(bert_folder))) == {
        bert.config.hidden_dropout_prob,
        bert.config.attention_probs_dropout_prob,
    }
    model = LampModel.from_bert(make_config(bert_folder, dropout=0.0)).train()
    assert ps(model) == {0.0} and model.bert_config.attention_probs_dropout_prob == 0.0
    ids, text_mask = model.tokenize(TEXTS)
    first = model(ids, text_mask, motion.features, motion.lengths, motion.codes).parts["contrastive"]
    again = model(ids, text_mask, motion.features, motion.lengths, motion.codes).parts["contrastive"]
    assert torch.equal(first, again)  # without dropout a training-mode pass is deterministic
    with pytest.raises(ValueError, match="dropout"):
        make_config(bert_folder, dropout=1.0)
