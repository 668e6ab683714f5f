"""The motion VQ-VAE: shapes for both skeletons, length masks, EMA codebook, dead-code reset,
straight-through gradients, the paper's sizes."""

from __future__ import annotations

import math

import pytest
import torch

from backend.models.vqvae import VQVAE, VQVAEConfig, count_parameters, perplexity_from_counts


def tiny_config(input_dim: int = 263, num_joints: int = 22, **changes) -> VQVAEConfig:
    values = dict(input_dim=input_dim, num_joints=num_joints, num_codes=32, code_dim=16, width=32)
    values.update(changes)
    return VQVAEConfig(**values)


def smooth_motion(batch: int, frames: int, dim: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    t = torch.arange(frames, dtype=torch.float32)[None, :, None] / 20
    freq = torch.rand(batch, 1, dim, generator=generator) * 2 + 0.2
    phase = torch.rand(batch, 1, dim, generator=generator) * 6
    return torch.sin(2 * math.pi * freq * t + phase)


@pytest.mark.parametrize("dim, joints", [(263, 22), (251, 21)])
def test_encode_decode_shapes_for_both_skeletons(dim, joints):
    torch.manual_seed(0)
    model = VQVAE(tiny_config(dim, joints)).eval()
    motion = smooth_motion(3, 48, dim)
    indices, latents = model.encode(motion)
    assert indices.shape == (3, 12) and indices.dtype == torch.long
    assert latents.shape == (3, 12, 16)
    assert model.decode(indices).shape == (3, 48, dim)
    assert model.config.position_slice == slice(4, 4 + (joints - 1) * 3)


def test_padded_clip_encodes_and_decodes_as_it_does_alone():
    torch.manual_seed(0)
    model = VQVAE(tiny_config())
    model.train()
    model(smooth_motion(4, 64, 263))  # initialises the codebook from data
    model.eval()
    motion = smooth_motion(2, 64, 263, seed=1)
    mask = torch.ones(2, 64, dtype=torch.bool)
    mask[1, 40:] = False
    motion[1, 40:] = 1e3  # garbage in the padding must not matter
    indices, latents = model.encode(motion, mask)
    alone_indices, alone_latents = model.encode(motion[1:2, :40])
    assert torch.equal(indices[1, :10], alone_indices[0])
    assert torch.allclose(latents[1, :10], alone_latents[0], atol=1e-5)
    assert (indices[1, 10:] == -1).all() and (indices[0] >= 0).all()

    decoded = model.decode(indices.clamp(min=0), torch.tensor([16, 10]))
    alone = model.decode(alone_indices)
    assert torch.allclose(decoded[1, :40], alone[0], atol=1e-5)
    assert (decoded[1, 40:] == 0).all()


def test_padding_never_enters_loss_or_codebook_statistics():
    motion = smooth_motion(3, 64, 263)
    mask = torch.ones(3, 64, dtype=torch.bool)
    mask[0, 24:] = False
    mask[2, 52:] = False
    results = []
    for padding_value in (0.0, 50.0):
        torch.manual_seed(0)
        model = VQVAE(tiny_config()).train()
        padded = motion.clone()
        padded[~mask] = padding_value
        outputs = [model(padded, mask) for _ in range(3)]
        results.append((outputs[-1], {k: v.clone() for k, v in model.quantizer.state_dict().items()}))
    (out_a, codebook_a), (out_b, codebook_b) = results
    assert torch.equal(out_a.loss, out_b.loss)
    assert torch.equal(out_a.perplexity, out_b.perplexity)
    for name in codebook_a:
        assert torch.equal(codebook_a[name], codebook_b[name]), name


def test_dead_codes_are_reset_to_encoder_outputs():
    torch.manual_seed(0)
    model = VQVAE(tiny_config()).train()
    motion = smooth_motion(4, 64, 263)
    model(motion)
    quantizer = model.quantizer
    dead = torch.tensor([3, 7, 11])
    far_away = torch.full((3, quantizer.codebook.shape[1]), 1e4)
    quantizer.codebook[dead] = far_away  # no latent is ever nearest to these
    quantizer.ema_sum[dead] = far_away * 0.5
    quantizer.ema_count[dead] = 0.5
    output = model(motion)
    assert int(output.num_reset) >= 3
    with torch.no_grad():
        latents = model.encode(motion)[1].reshape(-1, quantizer.codebook.shape[1])
    distance_to_data = torch.cdist(quantizer.codebook[dead], latents).min(dim=1).values
    assert (distance_to_data < 1.0).all(), distance_to_data
    assert (quantizer.ema_count[dead] >= 0.99).all()


def test_live_code_follows_the_ema_of_its_latents():
    torch.manual_seed(0)
    model = VQVAE(tiny_config(num_codes=4, dead_code_threshold=0.0)).train()
    quantizer = model.quantizer
    latents = torch.randn(10, 16)
    quantizer.initialize(latents)
    before_sum, before_count = quantizer.ema_sum.clone(), quantizer.ema_count.clone()
    assigned = torch.zeros(10, dtype=torch.long)  # all latents to code 0
    quantizer.update(latents, assigned)
    expected_sum = 0.99 * before_sum[0] + 0.01 * latents.sum(0)
    expected_count = 0.99 * before_count[0] + 0.01 * 10
    assert torch.allclose(quantizer.codebook[0], expected_sum / expected_count, atol=1e-6)
    assert torch.allclose(quantizer.codebook[1], before_sum[1] * 0.99 / (before_count[1] * 0.99), atol=1e-6)


def test_straight_through_gradient_reaches_the_encoder_not_the_codebook():
    torch.manual_seed(0)
    model = VQVAE(tiny_config()).train()
    output = model(smooth_motion(2, 32, 263))
    output.loss.backward()
    assert model.encoder.stem.weight.grad is not None and model.encoder.stem.weight.grad.abs().sum() > 0
    assert model.decoder.head.weight.grad.abs().sum() > 0
    assert not model.quantizer.codebook.requires_grad
    names = {name for name, _ in model.named_parameters()}
    assert not any(name.startswith("quantizer") for name in names)


def test_loss_falls_on_a_handful_of_clips():
    torch.manual_seed(0)
    model = VQVAE(tiny_config()).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    motion = smooth_motion(4, 32, 263)
    losses = []
    for _ in range(40):
        output = model(motion)
        optimizer.zero_grad()
        output.loss.backward()
        optimizer.step()
        losses.append(float(output.loss.detach()))
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5, losses


def test_bad_inputs_raise_clear_errors():
    model = VQVAE(tiny_config()).eval()
    with pytest.raises(ValueError, match="multiple of 4"):
        model.encode(torch.zeros(1, 30, 263))
    with pytest.raises(ValueError, match="263"):
        model.encode(torch.zeros(1, 32, 251))
    with pytest.raises(ValueError, match="indices"):
        model.decode(torch.full((1, 4), 99))


def test_perplexity_of_uniform_and_single_code_histograms():
    assert float(perplexity_from_counts(torch.ones(8))) == pytest.approx(8.0)
    assert float(perplexity_from_counts(torch.tensor([5.0, 0, 0, 0]))) == pytest.approx(1.0)


def conv_parameters(in_channels: int, out_channels: int, kernel: int) -> int:
    return in_channels * out_channels * kernel + out_channels


def test_paper_sizes_give_the_expected_parameter_count():
    config = VQVAEConfig()  # defaults are the paper's: 512 codes x 512 dims, width 512, depth 3, x4
    assert (config.num_codes, config.code_dim, config.width, config.depth, config.downsample) == (512, 512, 512, 3, 4)
    assert config.dilations == (9, 3, 1)
    w, d, c = 512, 263, 512
    resnet = 3 * (conv_parameters(w, w, 3) + conv_parameters(w, w, 1))
    encoder = conv_parameters(d, w, 3) + 2 * (conv_parameters(w, w, 4) + resnet) + conv_parameters(w, c, 3)
    decoder = (
        conv_parameters(c, w, 3)
        + 2 * (resnet + conv_parameters(w, w, 3))
        + conv_parameters(w, w, 3)
        + conv_parameters(w, d, 3)
    )
    model = VQVAE(config)
    assert count_parameters(model) == encoder + decoder
    assert tuple(model.quantizer.codebook.shape) == (512, 512)
