"""Motion-library query latency at 1k, 10k and 100k items (synthetic normalised embeddings).

- search: Library.best on a library written to disk and opened as the service opens it
  (embeddings memory-mapped, (N, D) pooled): every item scored exactly, then top-k;
- with --max-over-queries Q: the format 1 search for comparison, an exact max over Q query
  embeddings per item (N x Q x D floats in memory: 100k x 49 x 256 is 5 GB, so it is off by default);
- with --bundle: the text-encoding cost of that bundle and the whole text query (encode + search).

    .venv/bin/python benchmarks/bench_library.py [--sizes 1000 10000 100000] [--dims 256] [--k 5]
        [--repeats 20] [--bundle DIR] [--max-over-queries 49]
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

from backend import library as library_module  # noqa: E402
from backend.library import Item, Library  # noqa: E402


def synthetic_embeddings(count: int, dims: int, queries: int | None = None, seed: int = 0) -> np.ndarray:
    """(count, dims) or (count, queries, dims) float32 unit vectors, made in blocks to bound memory."""
    rng = np.random.default_rng(seed)
    shape = (count, dims) if queries is None else (count, queries, dims)
    out = np.empty(shape, dtype=np.float32)
    for start in range(0, count, 10_000):
        block = rng.standard_normal((min(10_000, count - start),) + shape[1:], dtype=np.float32)
        block /= np.linalg.norm(block, axis=-1, keepdims=True)
        out[start : start + len(block)] = block
    return out


def median_ms(function, repeats: int) -> float:
    function()  # warm-up (also pages a memory-mapped library in)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def written_library(folder: Path, embeddings: np.ndarray) -> Library:
    """A library of `embeddings` on disk in the current format, opened from there."""
    items = [
        Item(id=str(i), source=f"motions/{i}.npy", frames=196, fps=20.0, captions=[f"clip {i}"], base="library")
        for i in range(len(embeddings))
    ]  # (the motion files are never read: a search needs none)
    folder.mkdir(parents=True)
    library_module._commit(folder, "synthetic", "t2m", embeddings, items, None)  # the writer every update uses
    return Library.open(folder)


def max_over_queries_ms(count: int, queries: int, dims: int, text: np.ndarray, k: int, repeats: int) -> float:
    per_query = synthetic_embeddings(count, dims, queries)
    flat = per_query.reshape(-1, dims)

    def search():
        scores = (flat @ text).reshape(count, queries).max(axis=1)
        return np.argpartition(-scores, k)[:k]

    return median_ms(search, repeats)  # the arrays go with this frame


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000])
    parser.add_argument("--dims", type=int, default=256, help="embedding width (small preset: 256)")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--bundle", help="a bundle whose text encoder to time as well")
    parser.add_argument(
        "--max-over-queries",
        type=int,
        metavar="Q",
        help="also time format 1's max-over-queries scan with Q queries per item",
    )
    args = parser.parse_args()

    encode_ms = None
    if args.bundle:
        from backend.service.engine import Engine

        engine = Engine(args.bundle)
        engine.warm_up()
        encode_ms = median_ms(lambda: engine.embed_text(["a person walks forward and turns around"]), args.repeats)
        print(f"text encoding ({args.bundle}): {encode_ms:.1f} ms")
    rng = np.random.default_rng(1)
    text = rng.standard_normal(args.dims).astype(np.float32)
    text /= np.linalg.norm(text)
    header = "| items | D | library file (MB) | search, pooled (ms) |"
    rule = "|---|---|---|---|"
    if args.max_over_queries:
        header += f" max over {args.max_over_queries} queries (ms) |"
        rule += "---|"
    if encode_ms is not None:
        header += " text query total (ms) |"
        rule += "---|"
    print(header + "\n" + rule)
    with tempfile.TemporaryDirectory() as root:
        for size in args.sizes:
            library = written_library(Path(root) / f"lib-{size}", synthetic_embeddings(size, args.dims))
            search_ms = median_ms(lambda: library.best(text, args.k), args.repeats)
            megabytes = library.embeddings.nbytes / 1e6
            row = f"| {size} | {args.dims} | {megabytes:.1f} | {search_ms:.2f} |"
            if args.max_over_queries:
                row += (
                    f" {max_over_queries_ms(size, args.max_over_queries, args.dims, text, args.k, args.repeats):.1f} |"
                )
            if encode_ms is not None:
                row += f" {encode_ms + search_ms:.1f} |"
            print(row, flush=True)
            library = None  # its memory map closes before the next size is written
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
