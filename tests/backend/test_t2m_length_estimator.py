"""The length estimator: a classifier over token counts that never predicts below its minimum."""

from __future__ import annotations

import pytest
import torch

from backend.models.length_estimator import LengthEstimator, LengthEstimatorConfig
from backend.models.t2m import make_generators


def _fit(estimator: LengthEstimator, features: torch.Tensor, tokens: torch.Tensor, steps: int) -> None:
    optimizer = torch.optim.Adam(estimator.parameters(), lr=1e-2)
    for _ in range(steps):
        loss = estimator.loss(features, tokens)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_learns_a_text_to_length_mapping_and_respects_the_bounds():
    torch.manual_seed(0)
    config = LengthEstimatorConfig(input_dim=6, hidden=32, max_tokens=49, min_tokens=10, dropout=0.0)
    estimator = LengthEstimator(config)
    features = torch.eye(6)[torch.arange(60) % 3]  # three kinds of caption
    tokens = torch.tensor([12, 30, 45])[torch.arange(60) % 3]
    _fit(estimator, features, tokens, steps=150)
    assert estimator.predict_tokens(torch.eye(6)[:3]).tolist() == [12, 30, 45]
    # the point estimate is the distribution's mean: half the mass on 20 and half on 30 gives 25
    with torch.no_grad():
        last = estimator.net[-1]
        last.weight.zero_()
        last.bias.fill_(-30.0)
        last.bias[[20, 30]] = 0.0
    assert estimator.predict_tokens(torch.randn(2, 6)).tolist() == [25, 25]
    logits = estimator(torch.randn(4, 6))
    assert logits.shape == (4, 50) and bool(torch.isinf(logits[:, :10]).all())
    sampled = estimator.predict_tokens(torch.randn(8, 6), make_generators(range(8)))
    assert bool(((sampled >= 10) & (sampled <= 49)).all())
    x = torch.randn(5, 6)
    assert torch.equal(
        estimator.predict_tokens(x, make_generators([1] * 5)), estimator.predict_tokens(x, make_generators([1] * 5))
    )


def _embed_words(texts):
    """A stand-in text encoder: one bag-of-letters row per text, so equal texts embed equally."""
    rows = torch.zeros(len(texts), 26)
    for row, text in enumerate(texts):
        for letter in text.lower():
            if letter.isascii() and letter.isalpha():
                rows[row, ord(letter) - ord("a")] += 1.0
    return rows / rows.sum(dim=1, keepdim=True).clamp(min=1.0)


def test_count_inputs_are_the_replaced_caption_and_the_numbers():
    estimator = LengthEstimator(LengthEstimatorConfig(input_dim=26, hidden=16, count_slots=2))
    five, three, none = estimator.inputs(
        _embed_words, ["a person claps five times", "a person claps three times", "a person claps"]
    )
    assert five.shape == (26 + 2 * 3,) and estimator.config.feature_dim == 32
    assert torch.equal(five[:26], three[:26])  # both read "a person claps several times"
    assert torch.equal(five[:26], _embed_words(["a person claps several times"])[0])
    assert five[26] == 1.0 and three[26] == 1.0 and five[27] > three[27] and five[28] > three[28]
    assert torch.equal(five[29:], torch.zeros(3))  # one count: the second slot is absent
    assert torch.equal(none[26:], torch.zeros(6))
    plain = LengthEstimator(LengthEstimatorConfig(input_dim=26, hidden=16))
    assert torch.equal(
        plain.inputs(_embed_words, ["a person claps five times"]), _embed_words(["a person claps five times"])
    )
    with pytest.raises(ValueError, match=r"\(batch, 32\)"):
        estimator(torch.zeros(2, 26))
    with pytest.raises(ValueError, match="count_slots"):
        LengthEstimatorConfig(count_slots=-1)
    assert LengthEstimatorConfig.from_dict({"input_dim": 26}).count_slots == 0  # records from before counts


def test_counts_tell_apart_captions_whose_words_are_the_same():
    torch.manual_seed(0)
    estimator = LengthEstimator(
        LengthEstimatorConfig(input_dim=26, hidden=64, max_tokens=49, min_tokens=4, dropout=0.0, count_slots=1)
    )
    words = {2: "two", 4: "four", 6: "six", 8: "eight"}
    texts = [f"a person claps {words[n]} times" for n in words] * 8
    tokens = torch.tensor([10 + 3 * n for n in words] * 8)  # one clap every three tokens
    features = estimator.inputs(_embed_words, texts)
    _fit(estimator, features, tokens, steps=300)
    four, five, six = estimator.predict_tokens(
        estimator.inputs(
            _embed_words, ["a person claps four times", "a person claps five times", "a person claps six times"]
        )
    ).tolist()
    assert (four, six) == (22, 28)  # the inputs' words are all "claps several times": the counts tell them apart
    assert four <= five <= six  # an unseen count stays within its neighbours' lengths
