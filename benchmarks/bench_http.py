"""Generation through the HTTP service vs the engine called directly, and throughput with
concurrent clients with and without request batching.

- latency: median of `--repeats` generate calls of one prompt (`--frames`, `--samples`), in-process
  Engine.generate vs POST /v1/generate on a `python -m backend serve --no-batching` subprocess
  with "joints_format" "list" and "base64" (all unbatched, one request at a time, interleaved); the
  overhead is (HTTP - direct) / direct and includes the client's decoding to a float32 array
  (json.loads + np.asarray, or json.loads + base64 + np.frombuffer; printed apart too: that part is
  the client's, whatever the service does), and the response bytes;
- throughput: `--clients` threads each sending `--requests` generate calls (different prompts,
  lengths and seeds) to a service with batching on and one with it off; requests per second.

    .venv/bin/python benchmarks/bench_http.py [--bundle DIR | --size tiny|small] [--frames 196]
        [--samples 1] [--repeats 20] [--clients 8] [--requests 10] [--threads N] [--json FILE]
        [--compare CHECKOUT]

With --compare another checkout's service (e.g. the code before a change) is measured in the same
interleaved rounds, on the same bundle: a second row of list and base64 figures against the same
direct call.

Without --bundle it builds a random bundle: "tiny" (the tests' models), "small" or "paper" (that
T2M preset's width and depth on the tiny VQ and LaMP): weights are random, the arithmetic of the
transformer is the real one. Timings depend on the machine and on whatever else runs on it: report them with the machine.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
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

from timing import interleaved_medians  # noqa: E402  (benchmarks/, the script's folder)

SIZES = {  # T2M widths and depths of the training presets (training/stages/t2m.py), on the tiny VQ and LaMP
    "tiny": None,
    "small": {"width": 128, "layers": 4, "heads": 4, "dropout": 0.0, "iterations": 10},
    "paper": {"width": 384, "layers": 6, "heads": 6, "dropout": 0.0, "iterations": 10},
}
PROMPTS = [
    "a person walks forward",
    "a man jumps up and down",
    "someone waves with the right hand",
    "a woman sits down slowly",
    "a person runs in a circle",
    "a man kicks with his left leg",
]


def launch(bundle: Path, batching: bool, threads: int, checkout: Path = REPO) -> tuple[subprocess.Popen, str, str]:
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": str(threads)}
    args = [sys.executable, "-m", "backend", "serve", "--bundle", str(bundle)] + ([] if batching else ["--no-batching"])
    process = subprocess.Popen(args, cwd=checkout, env=env, stdout=subprocess.PIPE, text=True)
    ready = json.loads(process.stdout.readline())
    base, token = f"http://127.0.0.1:{ready['port']}", ready["token"]
    for _ in range(600):
        if call(base, token, "/v1/health").get("status") != "loading":
            break
        time.sleep(0.1)
    return process, base, token


def call_raw(base: str, token: str, path: str, body: dict | None = None) -> bytes:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        base + path, data=data, headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=300) as response:
        return response.read()


def call(base: str, token: str, path: str, body: dict | None = None) -> dict:
    return json.loads(call_raw(base, token, path, body))


def generated_joints(base: str, token: str, body: dict):
    """POST /v1/generate and decode the samples' joints to one float32 array (M, T, J, 3), as a client would."""
    return decoded(call_raw(base, token, "/v1/generate", body))


def decoded(raw: bytes):
    """An answer's samples' joints as one float32 array (M, T, J, 3): json.loads, then np.asarray (list
    format) or base64 + np.frombuffer."""
    import numpy as np

    answer = json.loads(raw)
    if answer["joints_format"] == "base64":
        return np.stack(
            [np.frombuffer(base64.b64decode(s["joints"]), dtype="<f4").reshape(s["shape"]) for s in answer["samples"]]
        )
    return np.asarray([s["joints"] for s in answer["samples"]], dtype=np.float32)


def throughput(base: str, token: str, clients: int, requests: int, frames: int) -> float:
    def client(index: int) -> None:
        for i in range(requests):
            call(
                base,
                token,
                "/v1/generate",
                {
                    "text": PROMPTS[(index + i) % len(PROMPTS)],
                    "seed": index * 1000 + i,
                    "frames": max(4, frames - 4 * ((index + i) % 4)),
                },
            )

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(client, range(clients)))
    return clients * requests / (time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="a bundle with a t2m stage (default: a random one of --size)")
    parser.add_argument("--size", choices=tuple(SIZES), default="small")
    parser.add_argument("--frames", type=int, default=196)
    parser.add_argument("--samples", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=10)
    parser.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "0")) or os.cpu_count())
    parser.add_argument("--json", help="also write the figures here")
    parser.add_argument("--compare", help="another checkout whose service is measured alongside (same rounds)")
    args = parser.parse_args()

    import torch

    from backend.service.engine import Engine

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as temp:
        if args.bundle:
            bundle = Path(args.bundle)
        else:
            from tests.backend.bundle_helpers import make_tiny_full_bundle

            bundle = make_tiny_full_bundle(Path(temp), t2m_sizes=SIZES[args.size])
        engine = Engine(bundle, device="cpu", batching=False)
        body = {"text": PROMPTS[0], "frames": args.frames, "seed": 0, "samples": args.samples}
        packed = {**body, "joints_format": "base64"}
        process, base, token = launch(bundle, batching=False, threads=args.threads)
        other = (
            launch(bundle, batching=False, threads=args.threads, checkout=Path(args.compare)) if args.compare else None
        )
        try:
            answers = {
                name: call_raw(base, token, "/v1/generate", b) for name, b in (("list", body), ("base64", packed))
            }
            sizes = {name: len(answer) for name, answer in answers.items()}
            # the part of the overhead that is the client's own decoding of an answer already received
            decode_list, decode_base64 = interleaved_medians(
                [lambda: decoded(answers["list"]), lambda: decoded(answers["base64"])], args.repeats
            )
            rounds = [
                lambda: engine.generate(body["text"], frames=args.frames, seed=0, samples=args.samples)[0].joints(),
                lambda: generated_joints(base, token, body),
                lambda: generated_joints(base, token, packed),
            ]
            if other is not None:
                _, other_base, other_token = other
                rounds += [
                    lambda: generated_joints(other_base, other_token, body),
                    lambda: generated_joints(other_base, other_token, packed),
                ]
            medians = interleaved_medians(rounds, args.repeats)
            direct, http_list, http_base64 = medians[:3]
            compared = medians[3:]
            unbatched = throughput(base, token, args.clients, args.requests, args.frames)
        finally:
            for running in [process] + ([other[0]] if other is not None else []):
                running.terminate()
                running.wait(30)
        process, base, token = launch(bundle, batching=True, threads=args.threads)
        try:
            call(base, token, "/v1/generate", body)  # warm-up
            batched = throughput(base, token, args.clients, args.requests, args.frames)
        finally:
            process.terminate()
            process.wait(30)

    def overhead(http: float) -> float:
        return 100 * (http - direct) / direct

    figures = {
        "bundle": str(args.bundle or f"random {args.size}"),
        "frames": args.frames,
        "samples": args.samples,
        "threads": args.threads,
        "direct_ms": 1000 * direct,
        "http_ms": {"list": 1000 * http_list, "base64": 1000 * http_base64},
        "overhead_pct": {"list": overhead(http_list), "base64": overhead(http_base64)},
        "response_bytes": sizes,
        "client_decode_ms": {"list": 1000 * decode_list, "base64": 1000 * decode_base64},
        "clients": args.clients,
        "requests_per_client": args.requests,
        "throughput_rps": {"batching_off": unbatched, "batching_on": batched},
    }
    print(
        "| bundle | frames x samples | threads | engine direct ms | HTTP list ms (overhead, bytes) "
        "| HTTP base64 ms (overhead, bytes) | req/s batching off | req/s batching on |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print(
        f"| {figures['bundle']} | {args.frames} x {args.samples} | {args.threads} | {1000 * direct:.1f} "
        f"| {1000 * http_list:.1f} ({overhead(http_list):+.1f}%, {sizes['list']:,}) "
        f"| {1000 * http_base64:.1f} ({overhead(http_base64):+.1f}%, {sizes['base64']:,}) "
        f"| {unbatched:.1f} | {batched:.1f} |"
    )
    if compared:
        compared_list, compared_base64 = compared
        figures["compare"] = {
            "checkout": args.compare,
            "http_ms": {"list": 1000 * compared_list, "base64": 1000 * compared_base64},
            "overhead_pct": {"list": overhead(compared_list), "base64": overhead(compared_base64)},
        }
        print(
            f"| {args.compare} (same rounds) | {args.frames} x {args.samples} | {args.threads} | {1000 * direct:.1f} "
            f"| {1000 * compared_list:.1f} ({overhead(compared_list):+.1f}%) "
            f"| {1000 * compared_base64:.1f} ({overhead(compared_base64):+.1f}%) | – | – |"
        )
    print(
        f"of which the client's decoding of the answer (json.loads, then np.asarray or base64): list "
        f"{1000 * decode_list:.2f} ms ({100 * decode_list / direct:.1f}% of the direct call), base64 "
        f"{1000 * decode_base64:.2f} ms ({100 * decode_base64 / direct:.1f}%)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
