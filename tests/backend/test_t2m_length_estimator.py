"""The length estimator: a classifier over token counts that never predicts below its minimum."""

from __future__ import annotations

import torch

from backend.models.length_estimator import LengthEstimator, LengthEstimatorConfig
from backend.models.t2m import make_generators


def test_learns_a_text_to_length_mapping_and_respects_the_bounds():
    torch.manual_seed(0)
    config = LengthEstimatorConfig(input_dim=6, hidden=32, max_tokens=49, min_tokens=10, dropout=0.0)
    estimator = LengthEstimator(config)
    features = torch.eye(6)[torch.arange(60) % 3]  # three kinds of caption
    tokens = torch.tensor([12, 30, 45])[torch.arange(60) % 3]
    optimizer = torch.optim.Adam(estimator.parameters(), lr=1e-2)
    for _ in range(150):
        loss = estimator.loss(features, tokens)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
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
    assert torch.equal(estimator.predict_tokens(x, make_generators([1] * 5)),
                       estimator.predict_tokens(x, make_generators([1] * 5)))
