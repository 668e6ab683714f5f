"""Motion-library query latency at 1k, 10k and 100k items (synthetic normalised embeddings).

- search: exact max-over-queries scoring of every item + top-k (Library.best), the library's
  search path after the text is embedded; also a pooled (N, D) scan for comparison (one vector per
  motion, the other similarity Stage 2's evaluation reports);
- with --bundle: the text-encoding cost of that bundle and the whole text query (encode + search).

    .venv/bin/python benchmarks/bench_library.py [--sizes 1000 10000 100000] [--queries 49] [--dims 256]
        [--k 5] [--repeats 10] [--bundle DIR]

Memory: N x queries x dims x 4 bytes (100k x 49 x 256: 5 GB).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from backend.library import Item, Library  # noqa: E402


def synthetic_embeddings(count: int, queries: int, dims: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((count, queries, dims), dtype=np.float32)
    for start in range(0, count, 10_000):
        block = rng.standard_normal((min(10_000, count - start), queries, dims), dtype=np.float32)
        block /= np.linalg.norm(block, axis=-1, keepdims=True)
        out[start:start + len(block)] = block
    return out


def median_ms(function, repeats: int) -> float:
    function()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000])
    parser.add_argument("--queries", type=int, default=49, help="query embeddings per motion (small preset: 49)")
    parser.add_argument("--dims", type=int, default=256, help="embedding width (small preset: 256)")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--bundle", help="a bundle whose text encoder to time as well")
    args = parser.parse_args()

    encode_ms = None
    if args.bundle:
        from backend.engine import Engine

        engine = Engine(args.bundle)
        engine.warm_up()
        encode_ms = median_ms(lambda: engine.embed_text(["a person walks forward and turns around"]), args.repeats)
        print(f"text encoding ({args.bundle}): {encode_ms:.1f} ms")
    rng = np.random.default_rng(1)
    text = rng.standard_normal(args.dims).astype(np.float32)
    text /= np.linalg.norm(text)
    print(f"| items | Q x D | search max-over-queries (ms) | pooled scan (ms) |"
          + (" text query total (ms) |" if encode_ms is not None else ""))
    print("|---|---|---|---|" + ("---|" if encode_ms is not None else ""))
    for size in args.sizes:
        embeddings = synthetic_embeddings(size, args.queries, args.dims)
        items = [Item(id=str(i), source="", frames=196, fps=20.0, captions=[f"clip {i}"]) for i in range(size)]
        library = Library(Path(tempfile.gettempdir()), {"bundle_hash": "synthetic"}, embeddings, items)
        search_ms = median_ms(lambda: library.best(text[None], args.k), args.repeats)
        pooled = embeddings.mean(axis=1)
        pooled /= np.linalg.norm(pooled, axis=1, keepdims=True)
        pooled_ms = median_ms(lambda: np.argpartition(-(pooled @ text), args.k)[: args.k], args.repeats)
        row = f"| {size} | {args.queries} x {args.dims} | {search_ms:.1f} | {pooled_ms:.1f} |"
        if encode_ms is not None:
            row += f" {encode_ms + search_ms:.1f} |"
        print(row, flush=True)
        del embeddings, library, pooled
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
