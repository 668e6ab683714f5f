"""Captioning latency per motion (greedy and beam search) and the cost of one M2T training step.

    .venv/bin/python benchmarks/bench_caption.py [--run M2T_RUN_OR_BUNDLE] [--threads 2] [--beams 5]
        [--max-new-tokens 32] [--batch 16] [--train-batch 8] [--repeats 3]

With --run (an M2T run or a bundle), the trained captioner captions real query outputs of its LaMP model on
random motions; without, a fresh captioner on the packaged SmolLM2 (random projection) captions
random query outputs, which usually runs to --max-new-tokens (an upper bound; a trained model stops at
its end-of-sequence token). Prints the median wall seconds per motion and the tokens generated; for
the training step also the CPU seconds (process time), which do not depend on other load.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

CAPTIONS = [
    "a person walks forward four steps and then turns around to the left",
    "someone jumps twice in place",
    "the man waves his right hand and then sits down on the floor",
    "a person jogs in a circle clockwise",
]


def _median_time(fn, repeats: int) -> tuple[float, float, object]:
    """(median wall seconds, median process seconds, last result) after one warm-up call."""
    result = fn()
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), result


def _captioner(run: str | None):
    from backend.models.m2t import M2TConfig, build_captioner

    if run is None:
        torch.manual_seed(0)
        return build_captioner(M2TConfig()).eval(), None
    from training.stages.m2t import load_m2t

    trained = load_m2t(run)
    return trained.captioner, trained


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run", default=None, help="a trained M2T run or a bundle (default: a fresh SmolLM2 captioner)"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--beams", type=int, default=5)
    parser.add_argument("--max-new-tokens", type=int, default=32)
    parser.add_argument("--batch", type=int, default=16, help="motions per batched greedy call")
    parser.add_argument("--train-batch", type=int, default=8, help="batch of the timed training step (0: skip)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    captioner, trained = _captioner(args.run)
    config = captioner.config
    generator = torch.Generator().manual_seed(0)
    if trained is not None:  # what the captioner reads of random (normalised) motions through the run's LaMP
        from backend.models.m2t import captioner_inputs

        motion = torch.randn(args.batch, 196, trained.lamp.normalizer.mean.shape[0], generator=generator)
        tokens = trained.lamp.encoder(motion, torch.full((args.batch,), 196))
        inputs = captioner_inputs(trained.lamp.model, tokens.features, tokens.lengths, config.reads_motion_tokens)
    else:
        from backend.models.m2t import CaptionerInputs

        inputs = CaptionerInputs(torch.randn(args.batch, config.num_queries, config.query_dim, generator=generator))

    def count_tokens(texts: list[str]) -> float:
        return statistics.mean(len(captioner.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts)

    print(
        f"captioner: {config.llm or 'packaged SmolLM2-135M-Instruct'}, {args.threads} threads, "
        f"max {args.max_new_tokens} new tokens"
    )
    rows = [("greedy, 1 motion", 1, 1, False), (f"beam {args.beams}, 1 motion", args.beams, 1, False)]
    # reranking needs the LaMP model (a trained run has it); it also reranks the config's samples
    reranked_label = (
        f"beam {args.beams}" + (f" + {config.rerank_samples} samples" if config.rerank_samples else "") + " + rerank"
    )
    if captioner.lamp is not None:
        rows.append((reranked_label, args.beams, 1, True))
    rows.append((f"greedy, batch of {args.batch}", 1, args.batch, False))
    times = {}
    for label, beams, batch, rerank in rows:
        wall, _, texts = _median_time(
            lambda: captioner.caption(inputs[:batch], beams=beams, max_new_tokens=args.max_new_tokens, rerank=rerank),
            args.repeats,
        )
        times[label] = wall / batch
        print(f"{label:>28}: {wall / batch:.3f} s per motion ({count_tokens(texts):.1f} tokens per caption)")
    if captioner.lamp is not None:
        plain, reranked = times[f"beam {args.beams}, 1 motion"], times[reranked_label]
        print(f"{'shipped / plain beam':>28}: {reranked / plain:.3f}x")

    if args.train_batch > 0:
        batch = args.train_batch
        texts = [CAPTIONS[i % len(CAPTIONS)] for i in range(batch)]
        step_inputs = inputs[[0] * batch]
        optimizer = torch.optim.AdamW([p for p in captioner.parameters() if p.requires_grad], lr=1e-4)
        captioner.train()

        def step():
            loss, _ = captioner(step_inputs, texts)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        wall, cpu, _ = _median_time(step, args.repeats)
        print(
            f"training step, batch {batch}: {wall:.2f} s wall, {cpu:.2f} s CPU "
            f"(on {args.threads} free cores about {cpu / args.threads:.2f} s)"
        )


if __name__ == "__main__":
    main()
