"""VQ-VAE speed on this machine, both presets side by side.

- training throughput: samples/s of full training steps (forward, backward, clipping, AdamW) at the
  preset's window, on synthetic normalised motion; the batch is the preset's unless --batch caps it
  (the paper's 256 x 196 takes minutes a step on a laptop CPU);
- latency of encode (196 frames -> 49 codes) and decode (49 codes -> 196 frames) for one clip.

    .venv/bin/python benchmarks/bench_vq.py [--device auto] [--steps 5] [--batch 64] [--repeats 20]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from backend.models.vqvae import VQVAE, count_parameters  # noqa: E402
from training.infra import autocast, build_adamw, resolve_device  # noqa: E402
from training.stages.vq import PRESETS  # noqa: E402

CLIP_FRAMES = 196


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def training_throughput(preset, device: torch.device, batch: int, steps: int) -> tuple[float, float]:
    """(samples/s, seconds per step): median over `steps` timed steps after two warm-up steps."""
    torch.manual_seed(0)
    model = VQVAE(preset.model_config(263, 22)).to(device).train()
    optimizer = build_adamw(model, preset.train.lr, preset.train.weight_decay, preset.train.betas)
    motion = torch.randn(batch, preset.window, 263, device=device)
    mask = torch.ones(batch, preset.window, dtype=torch.bool, device=device)
    mask[::2, preset.window // 2 :] = False  # padding as real batches have it
    times = []
    for step in range(steps + 2):
        synchronize(device)
        start = time.perf_counter()
        with autocast(device):
            loss = model(motion, mask).loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), preset.train.grad_clip)
        optimizer.step()
        synchronize(device)
        if step >= 2:
            times.append(time.perf_counter() - start)
    per_step = statistics.median(times)
    return batch / per_step, per_step


def clip_latency(preset, device: torch.device, repeats: int) -> tuple[float, float, int]:
    """(encode ms, decode ms, parameters) for one 196-frame clip, median over `repeats`."""
    torch.manual_seed(0)
    model = VQVAE(preset.model_config(263, 22)).to(device)
    model.train()
    with torch.no_grad():
        model(torch.randn(4, 64, 263, device=device))  # a data-initialised codebook, as after training
    model.eval()
    clip = torch.randn(1, CLIP_FRAMES, 263, device=device)
    encode_times, decode_times = [], []
    for repeat in range(repeats + 2):
        synchronize(device)
        start = time.perf_counter()
        indices, _ = model.encode(clip)
        synchronize(device)
        middle = time.perf_counter()
        model.decode(indices)
        synchronize(device)
        if repeat >= 2:
            encode_times.append(middle - start)
            decode_times.append(time.perf_counter() - middle)
    return 1000 * statistics.median(encode_times), 1000 * statistics.median(decode_times), count_parameters(model)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda", "mps"))
    parser.add_argument("--steps", type=int, default=5, help="timed training steps per preset")
    parser.add_argument("--batch", type=int, default=64, help="largest training batch to time (default 64)")
    parser.add_argument("--repeats", type=int, default=20, help="timed encode/decode calls")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    args = parser.parse_args(argv)

    device = resolve_device(args.device)
    print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    rows = []
    for name in args.presets:
        preset = PRESETS[name]
        batch = min(preset.train.batch_size, args.batch)
        samples_per_s, per_step = training_throughput(preset, device, batch, args.steps)
        encode_ms, decode_ms, parameters = clip_latency(preset, device, args.repeats)
        rows.append((name, parameters, f"{batch} x {preset.window}", samples_per_s, per_step, encode_ms, decode_ms))

    print()
    print(
        "| preset | parameters | batch x window | train samples/s | s/step | encode 196 frames (ms) | decode 49 codes (ms) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, parameters, shape, samples_per_s, per_step, encode_ms, decode_ms in rows:
        print(
            f"| {name} | {parameters / 1e6:.2f}M | {shape} | {samples_per_s:.1f} | {per_step:.3f} | {encode_ms:.1f} | {decode_ms:.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
