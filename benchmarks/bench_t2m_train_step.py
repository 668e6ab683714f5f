"""What a small-preset T2M training step spends on dropout masks and VQ codes, side by side.

    .venv/bin/python benchmarks/bench_t2m_train_step.py [--bundle models/default] [--threads 2] [--repeats 9]

Three comparisons, each the median over repeats taken in turn, in one run:
  * the step's dropout calls (input, attention probabilities, residuals and feed-forward of every
    layer, at the step's shapes), forward and backward: torch's `F.dropout` against
    `backend.models.dropout.dropout`;
  * the VQ codes of a batch of 196-frame crops: the bundle's frozen encoder on every step against
    `CropCodes` once it holds the crops;
  * the whole training step (codes, cached conditions, forward, backward, AdamW) as the trainer runs
    it now, with the encoder pass that a cold crop cache adds.
The model is the small preset's shape with random weights (the time does not depend on them); the
VQ encoder is the bundle's.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from timing import interleaved_medians  # noqa: E402  (benchmarks/, the script's folder)

from backend.models.dropout import dropout as cheap_dropout  # noqa: E402
from backend.models.t2m import MaskedTokenTransformer, masked_token_loss  # noqa: E402
from training.infra.device import autocast, uses_bf16  # noqa: E402

FRAMES = 196


def dropout_shapes(config, batch: int) -> list[tuple[int, ...]]:
    """The shapes the step drops out: the input, then per layer the attention probabilities, the
    attention output and the feed-forward output."""
    length = config.prefix_length + config.max_tokens
    rows = (batch, length, config.width)
    return [rows] + [(batch, config.heads, length, length), rows, rows] * config.layers


def dropout_pass(shapes, p: float, function):
    inputs = [torch.randn(shape, requires_grad=True) for shape in shapes]

    def run():
        total = sum(function(x, p).sum() for x in inputs)
        total.backward()

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default="models/default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from backend.bundle import load_bundle, load_vq_model
    from backend.models.lamp import FrozenMotionEncoder
    from training.stages.t2m import PRESETS, CropCodes

    bundle = load_bundle(args.bundle)
    encoder = FrozenMotionEncoder(load_vq_model(bundle))
    preset = PRESETS["small"]
    t2m_stage = bundle.stages["t2m"].config
    config = replace(
        preset.model,
        **{k: t2m_stage[k] for k in ("num_codes", "max_tokens", "condition_dim", "num_queries") if k in t2m_stage},
    )
    batch = preset.train.batch_size
    print(
        f"small preset: batch {batch}, width {config.width}, {config.layers} layers, "
        f"sequence {config.prefix_length} + {config.max_tokens}; {args.threads} threads"
    )

    shapes = dropout_shapes(config, batch)
    torch_s, ours_s = interleaved_medians(
        [
            dropout_pass(shapes, config.dropout, lambda x, p: F.dropout(x, p, True)),
            dropout_pass(shapes, config.dropout, cheap_dropout),
        ],
        args.repeats,
    )
    print(
        f"dropout of one step ({len(shapes)} calls, fwd + bwd): torch {torch_s * 1e3:.1f} ms, "
        f"backend.models.dropout {ours_s * 1e3:.1f} ms, ratio {torch_s / ours_s:.2f}x"
    )

    torch.manual_seed(0)
    feature_dim = bundle.manifest["dims"]["features"]
    lengths = torch.randint(10, FRAMES // 4 + 1, (batch,)) * 4
    motion = torch.randn(batch, FRAMES, feature_dim) * (torch.arange(FRAMES)[None, :, None] < lengths[:, None, None])
    crops = {"motion": motion, "lengths": lengths, "ids": [f"clip{i}" for i in range(batch)], "offsets": [0] * batch}
    crop_codes = CropCodes(encoder)
    crop_codes(crops)
    encode_s, cached_s = interleaved_medians(
        [lambda: encoder(motion, lengths), lambda: crop_codes(crops)], args.repeats
    )
    print(
        f"VQ codes of {batch} crops: encoder {encode_s * 1e3:.1f} ms, CropCodes (held) {cached_s * 1e3:.2f} ms, "
        f"ratio {encode_s / cached_s:.0f}x"
    )

    model = MaskedTokenTransformer(config).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    condition = torch.randn(batch, config.prefix_length, config.condition_dim)  # as ConditionCache gives it

    device = torch.device("cpu")

    def step(cold: bool):
        if cold:
            encoder(motion, lengths)
        codes, token_lengths = crop_codes(crops)
        optimizer.zero_grad(set_to_none=True)
        with autocast(device, preset.train.precision):  # as the trainer runs the forward pass
            loss = masked_token_loss(model, config, codes, token_lengths, condition).loss
        loss.backward()
        optimizer.step()

    warm_s, cold_s = interleaved_medians([lambda: step(False), lambda: step(True)], args.repeats)
    precision = "bf16" if uses_bf16(device, preset.train.precision) else "fp32"
    print(
        f"training step ({precision}): {warm_s * 1e3:.0f} ms with the crops held, {cold_s * 1e3:.0f} ms encoding them, "
        f"ratio {cold_s / warm_s:.2f}x; {preset.train.total_steps} steps at the held rate: "
        f"{preset.train.total_steps * warm_s / 60:.0f} min"
    )


if __name__ == "__main__":
    main()
