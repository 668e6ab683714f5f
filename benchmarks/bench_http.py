"""Generation through the HTTP service vs the engine called directly, and throughput with
concurrent clients with and without request batching.

- latency: median of `--repeats` generate calls of one prompt (`--frames`, one sample), in-process
  Engine.generate vs POST /v1/generate on a `python -m backend serve --no-batching` subprocess
  (both unbatched, one request at a time, interleaved); the overhead is (HTTP - direct) / direct,
  and includes the client's JSON decoding;
- throughput: `--clients` threads each sending `--requests` generate calls (different prompts,
  lengths and seeds) to a service with batching on and one with it off; requests per second.

    .venv/bin/python benchmarks/bench_http.py [--bundle DIR | --size tiny|small] [--frames 196]
        [--repeats 20] [--clients 8] [--requests 10] [--threads N] [--json FILE]

Without --bundle it builds a random bundle: "tiny" (the tests' models), "small" or "paper" (that
T2M preset's width and depth on the tiny VQ and LaMP): weights are random, the arithmetic of the
transformer is the real one. Timings depend on the machine and on whatever else runs on it: report them with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(REPO))

SIZES = {  # T2M widths and depths of the training presets (training/stages/t2m.py), on the tiny VQ and LaMP
    "tiny": None,
    "small": {"width": 128, "layers": 4, "heads": 4, "dropout": 0.0, "iterations": 10},
    "paper": {"width": 384, "layers": 6, "heads": 6, "dropout": 0.0, "iterations": 10},
}
PROMPTS = ["a person walks forward", "a man jumps up and down", "someone waves with the right hand",
           "a woman sits down slowly", "a person runs in a circle", "a man kicks with his left leg"]


def launch(bundle: Path, batching: bool, threads: int) -> tuple[subprocess.Popen, str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(threads)}
    args = [sys.executable, "-m", "backend", "serve", "--bundle", str(bundle)] + ([] if batching else ["--no-batching"])
    process = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    ready = json.loads(process.stdout.readline())
    base, token = f"http://127.0.0.1:{ready['port']}", ready["token"]
    for _ in range(600):
        if call(base, token, "/v1/health").get("status") != "loading":
            break
        time.sleep(0.1)
    return process, base, token


def call(base: str, token: str, path: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(base + path, data=data, headers={"Authorization": f"Bearer {token}",
                                                                      "Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=300) as response:
        return json.loads(response.read())


def interleaved_medians(functions, repeats: int) -> list[float]:
    """Median seconds of each function, called in turn `repeats` times (after one warm-up each), so
    that a shared machine's load changes hit all of them alike."""
    for function in functions:
        function()
    times = [[] for _ in functions]
    for _ in range(repeats):
        for function, record in zip(functions, times):
            start = time.perf_counter()
            function()
            record.append(time.perf_counter() - start)
    return [statistics.median(t) for t in times]


def throughput(base: str, token: str, clients: int, requests: int, frames: int) -> float:
    def client(index: int) -> None:
        for i in range(requests):
            call(base, token, "/v1/generate", {"text": PROMPTS[(index + i) % len(PROMPTS)], "seed": index * 1000 + i,
                                               "frames": max(4, frames - 4 * ((index + i) % 4))})

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(client, range(clients)))
    return clients * requests / (time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="a bundle with a t2m stage (default: a random one of --size)")
    parser.add_argument("--size", choices=tuple(SIZES), default="small")
    parser.add_argument("--frames", type=int, default=196)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=10)
    parser.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "0")) or os.cpu_count())
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()

    import torch

    from backend.engine import Engine

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as temp:
        if args.bundle:
            bundle = Path(args.bundle)
        else:
            from tests.backend.bundle_helpers import make_tiny_full_bundle

            bundle = make_tiny_full_bundle(Path(temp), t2m_sizes=SIZES[args.size])
        engine = Engine(bundle, device="cpu", batching=False)
        body = {"text": PROMPTS[0], "frames": args.frames, "seed": 0}
        process, base, token = launch(bundle, batching=False, threads=args.threads)
        try:
            direct, http = interleaved_medians([lambda: engine.generate(body["text"], frames=args.frames, seed=0),
                                                lambda: call(base, token, "/v1/generate", body)], args.repeats)
            unbatched = throughput(base, token, args.clients, args.requests, args.frames)
        finally:
            process.terminate()
            process.wait(30)
        process, base, token = launch(bundle, batching=True, threads=args.threads)
        try:
            call(base, token, "/v1/generate", body)  # warm-up
            batched = throughput(base, token, args.clients, args.requests, args.frames)
        finally:
            process.terminate()
            process.wait(30)

    figures = {"bundle": str(args.bundle or f"random {args.size}"), "frames": args.frames, "threads": args.threads,
               "direct_ms": 1000 * direct, "http_ms": 1000 * http, "overhead_pct": 100 * (http - direct) / direct,
               "clients": args.clients, "requests_per_client": args.requests,
               "throughput_rps": {"batching_off": unbatched, "batching_on": batched}}
    print(f"| bundle | frames | threads | engine direct ms | HTTP ms | overhead | req/s batching off | req/s batching on |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {figures['bundle']} | {args.frames} | {args.threads} | {figures['direct_ms']:.1f} | {figures['http_ms']:.1f} "
          f"| {figures['overhead_pct']:+.1f}% | {unbatched:.1f} | {batched:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
