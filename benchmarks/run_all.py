"""Run the benchmarks one after another and keep what each printed, for the results report.

    .venv/bin/python benchmarks/run_all.py --json runs/pipeline-default/eval/benchmarks.json
        [--bundle models/default] [--m2t-run RUN] [--only t2m caption ...]

With --only, the other benchmarks' earlier outputs in --json are kept (each records its own date).

Each benchmark runs in its own process (as a user would run it), one at a time so that none
measures another's load; its output, command, exit status and wall time are stored. Put the file
in the pipeline's `eval/` folder and the bundle step carries it into the bundle, where `python -m
training report` prints it. Run on a quiet machine: the ratios are measured side by side inside
each benchmark, the absolute times are this machine's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backend.files import atomic_write_json  # noqa: E402


def commands(bundle: str, m2t_run: str | None) -> dict[str, list[str]]:
    caption = ["benchmarks/bench_caption.py", "--train-batch", "0", "--repeats", "3"]
    if m2t_run or (Path(bundle) / "m2t").is_dir():  # the trained captioner: a run, else the bundle's
        caption += ["--run", m2t_run or bundle]
    return {
        "t2m": ["benchmarks/bench_t2m.py", "--bundle", bundle],
        "fit_lock": ["benchmarks/bench_fit_lock.py", "--bundle", bundle],
        "t2m_train_step": ["benchmarks/bench_t2m_train_step.py", "--bundle", bundle],
        "lamp_train_step": ["benchmarks/lamp_step.py", "--repeats", "5"],
        "m2t_train_step": ["benchmarks/bench_m2t_train_step.py", "--bundle", bundle],
        "caption": caption,
        "library": ["benchmarks/bench_library.py", "--bundle", bundle],
        "http": ["benchmarks/bench_http.py", "--bundle", bundle],
        "body": ["benchmarks/bench_body.py"],
        "rig": ["benchmarks/bench_rig.py"],
    }


def shown_path(part: str) -> str:
    """A path inside the repository as the report shows it: relative to the repository root."""
    return os.path.relpath(part, ROOT) if part.startswith(str(ROOT) + os.sep) else part


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write the outputs")
    parser.add_argument("--bundle", default="models/default")
    parser.add_argument(
        "--m2t-run",
        default=None,
        help="a trained M2T run for the captioning benchmark "
        "(default: the bundle's captioner; a fresh one, an upper "
        "bound, when the bundle has none)",
    )
    parser.add_argument("--only", nargs="+", default=None, help="benchmarks to run (default all)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds one benchmark may take")
    args = parser.parse_args()
    # the benchmarks run from the repository root: paths given here are the caller's
    chosen = commands(str(Path(args.bundle).resolve()), str(Path(args.m2t_run).resolve()) if args.m2t_run else None)
    unknown = sorted(set(args.only or ()) - set(chosen))
    if unknown:
        parser.error(f"unknown benchmarks {unknown}; choose from {sorted(chosen)}")
    machine = {"cpu": cpu_name(), "cores": os.cpu_count(), "python": platform.python_version()}
    results = {}
    if args.only and Path(args.json).is_file():  # keep what the other benchmarks measured earlier, and where
        earlier = json.loads(Path(args.json).read_text())
        results = {
            name: {"measured": earlier.get("measured"), "machine": earlier.get("machine"), **entry}
            for name, entry in earlier.get("benchmarks", {}).items()
            if name in chosen
        }
    for name, command in chosen.items():
        if args.only and name not in args.only:
            continue
        start = time.monotonic()
        try:
            done = subprocess.run(
                [sys.executable, *command], cwd=ROOT, capture_output=True, text=True, timeout=args.timeout
            )
        except subprocess.TimeoutExpired as expired:
            partial = expired.stdout.decode(errors="replace") if isinstance(expired.stdout, bytes) else expired.stdout
            done = subprocess.CompletedProcess(command, 124, partial or "", f"timed out after {args.timeout:g} s")
        results[name] = {
            "command": " ".join(["python", *map(shown_path, command)]),
            "returncode": done.returncode,
            "measured": time.strftime("%Y-%m-%d"),
            "machine": machine,
            "seconds": round(time.monotonic() - start, 1),
            "output": done.stdout.strip() if done.returncode == 0 else (done.stdout + done.stderr).strip(),
        }
        print(f"{name}: exit {done.returncode} in {results[name]['seconds']:.0f} s", flush=True)
    atomic_write_json(args.json, {"machine": machine, "measured": time.strftime("%Y-%m-%d"), "benchmarks": results})
    ran = [result for name, result in results.items() if not args.only or name in args.only]
    return 0 if all(result["returncode"] == 0 for result in ran) else 1


if __name__ == "__main__":
    raise SystemExit(main())
