"""Time one LaMP (Stage 2) training step, and each objective alone, at a preset's sizes.

    .venv/bin/python benchmarks/lamp_step.py [--preset small] [--batch N] [--threads N] [--repeats 3]

Random motion features and codes stand in for the frozen VQ-VAE's (their cost is not included);
the captions are corpus-like sentences. Prints the median seconds per step (forward + backward +
AdamW) for all four objectives and for each one alone; then, side by side (steps taken in turn),
all four with the text generation on the contrastive pass's query keys and values (what the model
does) against its own full UniLM pass (`LampModel.reuse_contrastive_queries = False`).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import time

import torch
from timing import interleaved_medians  # noqa: E402  (benchmarks/, the script's folder)

from backend.models.lamp import LOSS_NAMES, LampModel
from training.stages.lamp import resolve_preset

CAPTIONS = [
    "a person walks forward four steps and then turns around to the left",
    "someone jumps twice in place",
    "the man waves his right hand and then sits down on the floor",
    "a person jogs in a circle clockwise",
]


def step_function(model: LampModel, batch: int, code_dim: int, num_codes: int):
    """One training step of `model` (forward, backward, AdamW) on a fixed random batch."""
    texts = [CAPTIONS[i % len(CAPTIONS)] + f" {i}" for i in range(batch)]
    ids, mask = model.tokenize(texts)
    tokens = model.config.num_queries
    generator = torch.Generator().manual_seed(0)
    features = torch.randn(batch, tokens, code_dim, generator=generator)
    lengths = torch.randint(10, tokens + 1, (batch,), generator=generator)
    codes = torch.randint(0, num_codes, (batch, tokens), generator=generator)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step():
        model.train()
        optimizer.zero_grad(set_to_none=True)
        model(ids, mask, features, lengths, codes).total.backward()
        optimizer.step()

    return step


def time_steps(model: LampModel, batch: int, code_dim: int, num_codes: int, repeats: int) -> float:
    step = step_function(model, batch, code_dim, num_codes)
    times = []
    for _ in range(repeats + 1):  # the first step warms up
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="small")
    parser.add_argument("--batch", type=int, default=None, help="default: the preset's")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--code-dim", type=int, default=64, help="VQ code width (small VQ preset: 64)")
    parser.add_argument("--num-codes", type=int, default=512)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    preset = resolve_preset(args.preset)
    batch = args.batch or preset.train.batch_size
    base = dataclasses.replace(preset.model, code_dim=args.code_dim, num_codes=args.num_codes)
    print(f"preset {preset.name}, batch {batch}, {args.threads} threads")
    for enabled in [LOSS_NAMES] + [(name,) for name in LOSS_NAMES]:
        weights = {f"{name}_weight": (1.0 if name in enabled else 0.0) for name in LOSS_NAMES}
        torch.manual_seed(0)
        model = LampModel.from_bert(dataclasses.replace(base, **weights))
        seconds = time_steps(model, batch, args.code_dim, args.num_codes, args.repeats)
        print(f"{'+'.join(enabled):>60}: {seconds:.3f} s/step ({1 / seconds:.3f} steps/s)")

    torch.manual_seed(0)
    reusing = LampModel.from_bert(base)
    own_pass = copy.deepcopy(reusing)
    own_pass.reuse_contrastive_queries = False
    steps = [step_function(model, batch, args.code_dim, args.num_codes) for model in (own_pass, reusing)]
    own_s, reuse_s = interleaved_medians(steps, args.repeats)
    print(
        f"all four, side by side: text generation in its own UniLM pass {own_s:.3f} s/step, on the contrastive "
        f"pass's queries {reuse_s:.3f} s/step, ratio {own_s / reuse_s:.3f}x"
    )


if __name__ == "__main__":
    main()
