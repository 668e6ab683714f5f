"""Sequences measured: seams, captions per segment against single clips, and speed (issue 40, item 1).

Ten 60 s sequences of 8 prompts (seeds 0..9, each seed with its own order of the prompts), made by
`backend.sequence.generate_sequence` with the bundle's defaults (skeleton fit and foot lock once
over the whole sequence), and for comparison ten single clips of each prompt at a segment's length
(seeds 0..9, `Engine.generate`, the same defaults). Reported:

- seams: per frame t, the change of every joint's velocity |v_t - v_(t-1)| (v_t = x_(t+1) - x_t,
  metres per frame), summarised over the joints as their mean (the body's) and as their max (the
  worst joint). A seam at frame s (the new segment's first) has its jump: the largest of that
  statistic at frames s - 1, s and s + 1 (the velocity changes that involve the frames on both
  sides), compared with 2x the median of the same statistic inside the two segments it joins
  (their frames outside every seam's blend window). Reported: the worst ratio and the fraction of
  seams at most 2x. Also the stricter window reading (the largest over the whole blend, from s - 1
  to s + BLEND_FRAMES + 1, which holds the model's own transition into the new prompt), each with
  its control: the same statistic over windows of the same width inside segments, away from
  seams, which says how often motion without a seam stays within 2x of its median.
- captions: each segment (its frames of the finished sequence) checked against its prompt by
  `training.eval.caption_checks.check_caption`, and each single clip against the same prompt:
  the pass rate per prompt and over all, for both.
- speed: seconds of motion made per second of wall time and per second of this process's CPU time
  (sequences: the whole `generate_sequence` call, fit and lock included; single clips:
  `Engine.generate` alike). On a shared machine the CPU figure is the steadier one.

With --bvh and --preview the first sequence is also written as BVH and as stick-figure strips, one
per segment (`training.corpus.preview.render_film_strip`, four poses each).

    nice -n 19 .venv/bin/python benchmarks/sequence_eval.py [--bundle models/default] [--sequences 10] \
        [--out benchmarks/results/sequence_eval.json] [--bvh docs/sequence_example.bvh] \
        [--preview docs/sequence_preview.png]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

PROMPTS = (
    "a person walks forward",
    "a person waves with the right hand",
    "a person jumps in place",
    "a person turns around to the left",
    "a person squats down and stands back up",
    "a person claps",
    "a person kicks with the right leg",
    "a person jogs forward",
)
BOUND = 2.0  # a seam's jump may be at most this many times the median inside segments


def velocity_changes(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean over joints, max over joints) of |v_t - v_(t-1)| per frame t (T,): NaN where undefined
    (the first frame and the last)."""
    velocity = np.diff(joints, axis=0)  # (T-1, J, 3): v_t from frame t to t+1
    change = np.linalg.norm(np.diff(velocity, axis=0), axis=-1)  # (T-2, J): at frames 1 .. T-2
    mean, worst = np.full(len(joints), np.nan), np.full(len(joints), np.nan)
    mean[1:-1], worst[1:-1] = change.mean(axis=1), change.max(axis=1)
    return mean, worst


def seam_windows(starts: list[int], frames: int, blend: int) -> list[tuple[int, int]]:
    """[first, last] frames of velocity change that each seam's blend touches: a seam at frame s
    (the new segment's first) corrects frames s .. s + blend - 1, whose velocity changes show from
    s - 1 to s + blend + 1."""
    return [(max(1, s - 1), min(frames - 2, s + blend + 1)) for s in starts]


def seam_ratios(joints: np.ndarray, bounds: list[tuple[int, int]], blend: int) -> dict:
    """Per seam (between consecutive [start, end) `bounds`) its jump (at frames s - 1 .. s + 1) and
    its window's largest change, each over the median inside the two segments it joins; and the
    control: the same window statistic at every position inside segments (away from seams) over
    that segment's median. For the body's mean over joints and the worst joint."""
    starts = [start for start, _ in bounds[1:]]
    windows = seam_windows(starts, len(joints), blend)
    inside = np.ones(len(joints), bool)
    inside[[0, -1]] = False
    for first, last in windows:
        inside[first : last + 1] = False
    width = windows[0][1] - windows[0][0] + 1 if windows else blend + 3
    out = {}
    for name, change in zip(("body", "worst_joint"), velocity_changes(joints)):
        medians = [float(np.median(change[a:b][inside[a:b]])) for a, b in bounds]
        jumps, window_ratios, jump_ratios = [], [], []
        for i, (s, (first, last)) in enumerate(zip(starts, windows)):
            (a, _), (_, b) = bounds[i], bounds[i + 1]
            reference = float(np.median(change[a:b][inside[a:b]]))
            jumps.append(float(change[s - 1 : s + 2].max()))
            jump_ratios.append(jumps[-1] / reference)
            window_ratios.append(float(change[first : last + 1].max()) / reference)
        control = []
        for (a, b), median in zip(bounds, medians):
            for first in range(a, b - width + 1):
                if inside[first : first + width].all():
                    control.append(float(change[first : first + width].max()) / median)
        out[name] = {
            "segment_medians": medians,
            "jumps": jumps,
            "jump_ratios": jump_ratios,
            "window_ratios": window_ratios,
            "control_window_ratios": control,
        }
    return out


def _orders(prompts: tuple[str, ...], seeds: list[int]) -> list[list[str]]:
    """Each seed's own order of the prompts: every prompt follows many others over the seeds."""
    return [list(np.random.default_rng(seed).permutation(prompts)) for seed in seeds]


def _checked(joints: np.ndarray, prompt: str, fps: float) -> bool:
    from training.eval.caption_checks import check_caption

    return bool(check_caption(joints, prompt, skeleton="t2m", fps=fps).passed)


def run(bundle: str, sequences: int, seconds: float, prompts: tuple[str, ...]) -> tuple[dict, object]:
    from backend.sequence import BLEND_FRAMES, generate_sequence
    from backend.service.engine import Engine

    engine = Engine(bundle, device="cpu", batching=False)
    engine.generate([prompts[0]], frames=40)  # load the models before timing
    fps = engine.bundle.fps
    per_segment = seconds / len(prompts)
    seeds = list(range(sequences))
    seams = {
        name: {"jump_ratios": [], "window_ratios": [], "control_window_ratios": [], "segment_medians": []}
        for name in ("body", "worst_joint")
    }
    in_sequence = {p: [] for p in prompts}
    made_seconds, wall, cpu = 0.0, 0.0, 0.0
    first = None
    for seed, order in zip(seeds, _orders(prompts, seeds)):
        started, started_cpu = time.perf_counter(), time.process_time()
        result = generate_sequence(engine, [(p, per_segment) for p in order], seed=seed)
        wall += time.perf_counter() - started
        cpu += time.process_time() - started_cpu
        made_seconds += len(result.joints) / fps
        joints = result.joints.astype(np.float64)
        ratios = seam_ratios(joints, [(span["start"], span["end"]) for span in result.segments], BLEND_FRAMES)
        for name in seams:
            for key in seams[name]:
                seams[name][key] += ratios[name][key]
        for span in result.segments:
            in_sequence[span["text"]].append(_checked(joints[span["start"] : span["end"]], span["text"], fps))
        if first is None:
            first = (result, order)
        worst = max(ratios["body"]["jump_ratios"])
        print(
            f"sequence {seed}: {len(joints)} frames in {time.perf_counter() - started:.1f} s, worst seam "
            f"{worst:.2f}x (body), passed {sum(in_sequence[p][-1] for p in prompts)}/{len(prompts)}",
            flush=True,
        )

    single = {p: [] for p in prompts}
    single_seconds, single_wall, single_cpu = 0.0, 0.0, 0.0
    for prompt in prompts:
        for seed in seeds:
            started, started_cpu = time.perf_counter(), time.process_time()
            sample = engine.generate([prompt], seconds=per_segment, seed=seed)[0].samples[0]
            single_wall += time.perf_counter() - started
            single_cpu += time.process_time() - started_cpu
            single_seconds += len(sample.joints) / fps
            single[prompt].append(_checked(sample.joints.astype(np.float64), prompt, fps))
        print(f"single '{prompt}': {sum(single[prompt])}/{len(seeds)}", flush=True)

    def rate(values: list[bool]) -> float:
        return float(np.mean(values)) if values else float("nan")

    def within(values: list[float]) -> float:
        return float(np.mean(np.asarray(values) <= BOUND))

    seam_summary = {
        name: {
            "seams": len(v["jump_ratios"]),
            "worst_ratio": max(v["jump_ratios"]),
            "median_ratio": float(np.median(v["jump_ratios"])),
            "fraction_within_2x": within(v["jump_ratios"]),
            "window": {
                "worst_ratio": max(v["window_ratios"]),
                "median_ratio": float(np.median(v["window_ratios"])),
                "fraction_within_2x": within(v["window_ratios"]),
                "control_median_ratio": float(np.median(v["control_window_ratios"])),
                "control_fraction_within_2x": within(v["control_window_ratios"]),
                "control_windows": len(v["control_window_ratios"]),
            },
            "median_inside_m_per_frame": float(np.median(v["segment_medians"])),
        }
        for name, v in seams.items()
    }
    captions = {
        p: {
            "in_sequence": rate(in_sequence[p]),
            "single_clip": rate(single[p]),
            "difference_points": 100 * (rate(in_sequence[p]) - rate(single[p])),
        }
        for p in prompts
    }
    all_sequence = [v for p in prompts for v in in_sequence[p]]
    all_single = [v for p in prompts for v in single[p]]
    report = {
        "what": "issue 40 item 1: sequences of prompts (benchmarks/sequence_eval.py)",
        "bundle": str(bundle),
        "bundle_hash": engine.bundle.hash,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "threads": _threads(),
        },
        "settings": {
            "sequences": sequences,
            "seconds": seconds,
            "prompts": list(prompts),
            "segment_seconds": per_segment,
            "seeds": seeds,
            "fps": fps,
            "blend_frames": BLEND_FRAMES,
            "guidance": "bundle default",
            "iterations": "bundle default",
            "foot_lock": True,
            "bound": f"seam jump <= {BOUND:g}x the median velocity change inside the segments it joins",
        },
        "seams": seam_summary,
        "captions": {
            "per_prompt": captions,
            "in_sequence": rate(all_sequence),
            "single_clip": rate(all_single),
            "difference_points": 100 * (rate(all_sequence) - rate(all_single)),
            "segments": len(all_sequence),
            "single_clips": len(all_single),
        },
        "speed": {
            "sequence_motion_seconds_per_wall_second": made_seconds / wall,
            "single_clip_motion_seconds_per_wall_second": single_seconds / single_wall,
            # the CPU time of this process (all its threads): steadier than wall time on a shared machine
            "sequence_motion_seconds_per_cpu_second": made_seconds / cpu,
            "single_clip_motion_seconds_per_cpu_second": single_seconds / single_cpu,
            "sequence_motion_seconds": made_seconds,
            "sequence_wall_seconds": wall,
            "sequence_cpu_seconds": cpu,
        },
    }
    return report, first


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def _write_examples(first, fps: float, bvh: Path | None, preview: Path | None) -> None:
    result, order = first
    if bvh is not None:
        from backend.files import atomic_write_text
        from backend.motion.bvh import write_bvh

        # the root's position channels only (the fitted bones are rigid: exact), and the motion's numbers to
        # 0.001 (degrees, metres) instead of write_bvh's 0.000001: a third smaller, nothing a rig can show lost
        write_bvh(bvh, result.joints, skeleton="t2m", fps=fps, position_channels="root")
        head, motion = bvh.read_text(encoding="ascii").split("Frame Time:", 1)
        time_line, *rows = motion.strip("\n").split("\n")
        rows = [" ".join(f"{float(v):.3f}" for v in row.split()) for row in rows]
        atomic_write_text(bvh, head + "Frame Time:" + time_line + "\n" + "\n".join(rows) + "\n", encoding="ascii")
        print(f"wrote {bvh} ({bvh.stat().st_size / 1e6:.2f} MB)")
    if preview is not None:
        write_preview(result, fps, preview)
        print(f"wrote {preview}")


def write_preview(result, fps: float, path: Path, poses: int = 4, columns: int = 2) -> None:
    """A film strip per segment (`training.corpus.preview.render_film_strip`: `poses` poses evenly over
    its frames of the finished sequence, titled with its times and prompt), laid out `columns` wide."""
    import tempfile

    from PIL import Image

    from backend.files import atomic_write
    from training.corpus.preview import render_film_strip

    with tempfile.TemporaryDirectory() as folder:
        strips = []
        for index, span in enumerate(result.segments):
            start, end = span["start"], span["end"]
            strip = render_film_strip(
                result.joints[start:end],
                [span["text"]],
                Path(folder) / f"{index}.png",
                skeleton="t2m",
                fps=fps,
                frames=poses,
                title=f"segment {index + 1}, {start / fps:.1f}-{end / fps:.1f} s of the sequence",
            )
            strips.append(Image.open(strip).convert("RGB"))
        width, height = max(s.width for s in strips), max(s.height for s in strips)
        rows = -(-len(strips) // columns)
        sheet = Image.new("RGB", (width * columns, height * rows), "white")
        for index, strip in enumerate(strips):  # in reading order: left to right, then down
            sheet.paste(strip, ((index % columns) * width, (index // columns) * height))
        atomic_write(path, lambda f: sheet.save(f, format="PNG", optimize=True))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", default=str(ROOT / "models" / "default"))
    parser.add_argument("--sequences", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each sequence (default 60)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "sequence_eval.json")
    parser.add_argument("--bvh", type=Path, help="write the first sequence as BVH here")
    parser.add_argument("--preview", type=Path, help="write a film strip of the first sequence here (PNG)")
    args = parser.parse_args(argv)
    report, first = run(args.bundle, args.sequences, args.seconds, PROMPTS)
    from backend.files import atomic_write_text

    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: report[k] for k in ("seams", "speed")}, indent=2))
    print(json.dumps({k: v for k, v in report["captions"].items() if k != "per_prompt"}, indent=2))
    _write_examples(first, report["settings"]["fps"], args.bvh, args.preview)
    return 0


if __name__ == "__main__":
    sys.exit(main())
