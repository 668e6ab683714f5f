"""Hostile request bodies at the body limit (issue #37, item 1): how long the service takes to
refuse (or accept) each, how much memory it takes for it, and whether /v1/health keeps answering
meanwhile; beside the same body parsed and validated by a direct call (backend.service.bodies.parse_body).

For each body (`--mb` MB, default just under the 32 MB limit) a `python -m backend serve`
subprocess on a tiny random bundle gets it over HTTP while a thread asks /v1/health every 50 ms:

- time: from the last byte sent to the answer (reading, parsing and validating the body);
- memory: the server's peak resident memory during the request above its resident memory before
  (Linux: /proc/PID/status VmHWM, reset through /proc/PID/clear_refs), in MB and as a multiple of
  the body's size;
- health: the slowest /v1/health answer while the body was being handled;
- direct: parse_body(model, body) in this process (needs this checkout's backend).

    .venv/bin/python benchmarks/bench_body.py [--mb 31.9] [--checkout DIR] [--only bools ...] [--json FILE]

`--checkout DIR` serves another checkout (e.g. the code before the fix) with the same bodies; the
bounds the issue sets: under 1 s, at most 10x the body's size and never over 1 GB of memory,
health within 0.5 s.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(REPO))

BOUNDS = {"seconds": 1.0, "times_body": 10.0, "memory_mb": 1024.0, "health_s": 0.5}


def _repeat(item: bytes, count: int) -> bytes:
    return b",".join([item] * count)


def bodies(size: int) -> dict[str, tuple[str, bytes, str]]:
    """name -> (path, body of about `size` bytes, what it is)."""
    from backend.service.limits import MAX_BODY_STRINGS, MAX_BODY_VALUES

    def fill(head: bytes, item: bytes, tail: bytes) -> bytes:  # items and their commas fill `size`
        return head + _repeat(item, max(1, (size - len(head) - len(tail)) // (len(item) + 1))) + tail

    valid = json.dumps({"joints": [[[0.1 * j, 1.0, 0.01 * t] for j in range(22)] for t in range(196)]}).encode()
    many_keys = b"{" + b",".join(b'"k%030d":1' % i for i in range(max(1, (size - 2) // 36))) + b"}"
    count = MAX_BODY_STRINGS // 2 - 100
    few_keys = (
        b'{"text":"a",' + b",".join(b'"k%d":"%s"' % (i, b"x" * (size // count - 12)) for i in range(count)) + b"}"
    )
    per_value = max(5, -(-size // (MAX_BODY_VALUES - 1000)))  # bytes a value and its comma: just under the cap
    near_cap = fill(b'{"features":[[', b"0." + b"1" * (per_value - 3), b"]]}")  # and its comma
    count = MAX_BODY_STRINGS - 100
    strings = b'{"joints":[[' + b",".join([b'"' + b"x" * (size // count - 3) + b'"'] * count) + b"]]}"
    return {
        "bools": ("/v1/caption", fill(b'{"joints":[[[', b"true", b"]]]}"), "one joint of booleans (the issue's case)"),
        "bool_points": ("/v1/caption", fill(b'{"joints":[[', b"[true,true,true]", b"]]}"), "points of booleans"),
        "zero_points": ("/v1/search", fill(b'{"library":"x","joints":[[', b"[0,0,0]", b"]]}"), "points of zeros"),
        "floats": ("/v1/caption", fill(b'{"features":[[', b"0.5", b"]]}"), "one frame of numbers"),
        "near_cap": ("/v1/caption", near_cap, "long numbers, just under the value cap"),
        "strings": ("/v1/embed", fill(b'{"joints":[[', b'"x"', b"]]}"), "strings for numbers"),
        "long_strings": ("/v1/embed", strings, "long strings for numbers, just under the string cap"),
        "nesting": ("/v1/embed", b"[" * (size // 2) + b"]" * (size // 2), "lists 16 million deep"),
        "keys": ("/v1/embed", many_keys, "an object of a million unknown fields"),
        "long_keys": ("/v1/embed", few_keys, "thousands of unknown fields of long texts"),
        "text": ("/v1/embed", b'{"text":"' + b"a" * (size - 12) + b'"}', "one long text"),
        "padded_valid": (
            "/v1/embed",
            valid[:-1] + b" " * max(0, size - len(valid)) + b"}",
            "a valid motion padded with spaces (accepted)",
        ),
    }


def launch(checkout: Path, bundle: Path) -> tuple[subprocess.Popen, int, str]:
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "backend", "serve", "--bundle", str(bundle)],
        cwd=checkout,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready = json.loads(process.stdout.readline())
    port, token = ready["port"], ready["token"]
    for _ in range(600):
        if health(port, token)[1].get("status") != "loading":
            break
        time.sleep(0.1)
    return process, port, token


def health(port: int, token: str, timeout: float = 30.0) -> tuple[float, dict]:
    start = time.perf_counter()
    request = urllib.request.Request(f"http://127.0.0.1:{port}/v1/health", headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(request, timeout=timeout) as response:
        return time.perf_counter() - start, json.loads(response.read())


def memory_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def attack(port: int, token: str, pid: int, path: str, body: bytes, timeout: float) -> dict:
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")  # resets the peak resident memory
    except OSError:
        pass
    before = memory_kb(pid, "VmRSS")
    slowest, stop = [0.0], threading.Event()

    def poll():
        while not stop.is_set():
            try:
                slowest[0] = max(slowest[0], health(port, token, timeout)[0])
            except OSError:
                slowest[0] = float("inf")
            time.sleep(0.05)

    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    connection.putrequest("POST", path)
    for name, value in (
        ("Authorization", f"Bearer {token}"),
        ("Content-Type", "application/json"),
        ("Content-Length", str(len(body))),
    ):
        connection.putheader(name, value)
    connection.endheaders()
    connection.send(body)
    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    sent = time.perf_counter()
    try:
        response = connection.getresponse()
        answer = response.read()
        status, seconds = response.status, time.perf_counter() - sent
    except OSError as error:
        status, seconds, answer = f"no answer ({type(error).__name__})", time.perf_counter() - sent, b""
    finally:
        stop.set()
        poller.join(timeout + 1)
        connection.close()
    peak = memory_kb(pid, "VmHWM")
    try:
        message = json.loads(answer).get("error", "")[:90]
    except ValueError:
        message = answer[:90].decode("latin-1")
    return {
        "status": status,
        "seconds": seconds,
        "memory_mb": max(0, peak - before) / 1024,
        "times_body": max(0, peak - before) * 1024 / len(body),
        "health_s": slowest[0],
        "error": message,
    }


def direct(path: str, body: bytes) -> float | None:
    try:
        from fastapi.exceptions import RequestValidationError

        from backend.service import schemas
        from backend.service.bodies import parse_body
    except ImportError:
        return None
    model = {
        "/v1/caption": schemas.CaptionRequest,
        "/v1/search": schemas.SearchRequest,
        "/v1/embed": schemas.MotionQuery,
    }[path]
    start = time.perf_counter()
    try:
        parse_body(model, body)
    except RequestValidationError:
        pass
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=float, default=31.9, help="body size in MB (default: just under the 32 MB limit)")
    parser.add_argument("--checkout", default=str(REPO), help="the checkout to serve (default this one)")
    parser.add_argument("--only", nargs="+", help="bodies to send (default all)")
    parser.add_argument("--timeout", type=float, default=300.0)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()

    from tests.backend.bundle_helpers import make_tiny_full_bundle

    size = int(args.mb * 1024 * 1024)
    chosen = {k: v for k, v in bodies(size).items() if not args.only or k in args.only}
    results = {}
    with tempfile.TemporaryDirectory() as temp:
        bundle = make_tiny_full_bundle(Path(temp), with_m2t=True)
        idle = 0.0
        for name, (path, body, what) in chosen.items():
            process, port, token = launch(Path(args.checkout), bundle)  # a fresh one each: memory as it starts
            try:
                idle = max(idle, max(health(port, token)[0] for _ in range(5)))
                result = attack(port, token, process.pid, path, body, args.timeout)
            finally:
                process.terminate()
                process.wait(30)
            same_code = Path(args.checkout).resolve() == REPO  # the direct call is this checkout's code
            result.update(path=path, bytes=len(body), what=what, direct_s=direct(path, body) if same_code else None)
            result["within_bounds"] = bool(
                isinstance(result["status"], int)
                and result["status"] < 500
                and result["seconds"] < BOUNDS["seconds"]
                and result["times_body"] <= BOUNDS["times_body"]
                and result["memory_mb"] <= BOUNDS["memory_mb"]
                and result["health_s"] <= BOUNDS["health_s"]
            )
            results[name] = result
    print(
        f"checkout {args.checkout}; bodies of {args.mb:g} MB; health idle at most {1000 * idle:.0f} ms; bounds: under "
        f"{BOUNDS['seconds']:g} s, at most {BOUNDS['times_body']:g}x the body and {BOUNDS['memory_mb']:g} MB, "
        f"health within {BOUNDS['health_s']:g} s"
    )
    print(
        "| body | endpoint | status | HTTP s | direct parse s | memory MB (x body) | slowest health s | bounds | answer |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        direct_s = "–" if r["direct_s"] is None else f"{r['direct_s']:.3f}"
        print(
            f"| {name}: {r['what']} | {r['path']} | {r['status']} | {r['seconds']:.3f} | {direct_s} "
            f"| {r['memory_mb']:.0f} ({r['times_body']:.1f}x) | {r['health_s']:.3f} "
            f"| {'ok' if r['within_bounds'] else 'OUT'} | {r['error'][:60]} |"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"mb": args.mb, "checkout": args.checkout, "bounds": BOUNDS, "bodies": results}, indent=2) + "\n"
        )
    return 0 if all(r["within_bounds"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
