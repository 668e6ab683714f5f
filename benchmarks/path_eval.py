"""Locomotion along a path: how close the pelvis stays, how well the body faces along it, and what
the warp does to the feet.

    nice -n 19 .venv/bin/python benchmarks/path_eval.py [--bundle models/default] [--seeds 5]
        [--prompts "a person walks|someone jogs|an old man walks slowly"] [--png docs/path_s_curve.png]
        [--json FILE] [--threads 1]

Paths (metres, ground x/z, starting at the origin facing +Z): a circle of radius 3 m (18.8 m), an S
curve (x = 2 sin(2 pi z / 16) for z in 0..16 m: 18.2 m, tightest radius 3.2 m) and a 20 m straight
line. Per prompt, path and seed (`backend.follow_path.generate_path_follow`): the pelvis's RMS ground
distance to the path (bound 10 cm), the mean angle of the hips' facing to the path's tangent (bound
15 degrees), and planted-foot sliding (backend.motion.plausibility.planted_foot_sliding, m/s) of the
result against the same generated locomotion unwarped, fitted and locked as the engine finishes a
clip (`finish_motion`), over the same frames (bound 1.2x: the seeds' mean over the unwarped mean).
Rows are means over the seeds; "no-lock" is the warped motion's sliding before the final lock.
--png draws the first prompt's first seed
on the S curve from above.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

BOUNDS = {"deviation_m": 0.10, "facing_deg": 15.0, "sliding_ratio": 1.2}


def paths() -> dict[str, np.ndarray]:
    angle = np.linspace(0.0, 2 * np.pi, 721)
    z = np.linspace(0.0, 16.0, 641)
    return {
        "circle r=3 m": np.stack([3.0 - 3.0 * np.cos(angle), 3.0 * np.sin(angle)], axis=-1),
        "S curve": np.stack([2.0 * np.sin(2 * np.pi * z / 16.0), z], axis=-1),
        "line 20 m": np.array([[0.0, 0.0], [0.0, 20.0]]),
    }


def measure(engine, prompt: str, path: np.ndarray, seed: int) -> tuple[dict, object]:
    from backend.follow_path import generate_path_follow
    from backend.generation import finish_motion
    from backend.motion.features import features_from_joints
    from backend.motion.path_follow import facing_error, path_deviation
    from backend.motion.plausibility import planted_foot_sliding

    fps = float(engine.bundle.fps)
    started = time.perf_counter()
    result = generate_path_follow(engine, prompt, path, seed=seed)
    elapsed = time.perf_counter() - started
    source = result.source
    unwarped = finish_motion(source, features_from_joints(source)[:, -4:], fps=fps).joints[: result.warp.frames]
    sliding, baseline = planted_foot_sliding(result.joints, fps), planted_foot_sliding(unwarped, fps)
    row = {
        "seed": seed,
        "deviation_m": path_deviation(result.joints, path),
        "facing_deg": facing_error(result.joints, path),
        "sliding": sliding,
        "sliding_unwarped": baseline,
        "sliding_ratio": sliding / baseline if baseline > 0 else (1.0 if sliding == 0 else float("inf")),
        "sliding_warp_unlocked": planted_foot_sliding(result.warp.joints, fps),
        "speed": result.speed,
        "seconds_generated": result.seconds,
        "seconds_used": result.warp.frames / fps,
        "reached_end": result.reached_end,
        "max_pelvis_drop": result.lock["max_pelvis_drop"],
        "wall_s": elapsed,
    }
    return row, result


def draw(result, path: np.ndarray, title: str, out: Path) -> None:
    """Top-down view of a followed path: the whole walk, and a close-up of its first bend. Seen from
    above (+Y toward the viewer) with +Z up the page, +X points left: the character's left (+X when
    it faces +Z) is on the page's left as it walks up the page."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from backend.motion.skeleton import T2M
    from backend.motion.skeleton_fit import body_forward

    joints = np.asarray(result.joints, dtype=np.float64)
    fps = result.fps
    planted = result.planted > 0.5
    forward = body_forward(joints)
    figure, axes = plt.subplots(1, 2, figsize=(11, 8.5), gridspec_kw={"width_ratios": [1, 1.6]})
    # the close-up: the stretch of the walk around the path's first bend (its largest |x|)
    bend = int(np.argmax(np.abs(joints[: len(joints) // 2, 0, 0])))
    window = slice(max(0, bend - int(2 * fps)), min(len(joints), bend + int(2 * fps)))
    for axis, frames, every, zoom in ((axes[0], slice(None), 1.0, False), (axes[1], window, 0.5, True)):
        part = joints[frames]
        axis.plot(
            path[:, 0], path[:, 1], color="0.6", lw=8 if zoom else 5, alpha=0.45, label="path", solid_capstyle="round"
        )
        axis.plot(part[:, 0, 0], part[:, 0, 2], color="tab:blue", lw=1.2, label="pelvis")
        for side, (ankle, toe, colour) in enumerate(((7, 10, "tab:green"), (8, 11, "tab:red"))):
            on = planted[frames, 2 * side]
            label = ("left" if side == 0 else "right") + " foot while planted"
            if zoom:  # the foot (ankle to toe) on every planted frame: a pinned foot draws one line
                for t in np.flatnonzero(on):
                    axis.plot(
                        part[t, [ankle, toe], 0],
                        part[t, [ankle, toe], 2],
                        color=colour,
                        lw=3,
                        alpha=0.5,
                        solid_capstyle="round",
                        label=label,
                    )
                    label = None
            else:
                axis.scatter(part[on, toe, 0], part[on, toe, 2], s=6, color=colour, alpha=0.7, zorder=3, label=label)
        step = max(1, int(round(every * fps)))
        start = frames.start or 0
        for t in range(start, start + len(part), step):
            for child, parent in enumerate(T2M.parents):
                if parent >= 0:
                    axis.plot(
                        joints[t, [parent, child], 0],
                        joints[t, [parent, child], 2],
                        color="k",
                        lw=0.8 if zoom else 0.6,
                        alpha=0.75,
                    )
            axis.annotate(
                "",
                xy=(joints[t, 0, 0] + 0.35 * forward[t, 0], joints[t, 0, 2] + 0.35 * forward[t, 2]),
                xytext=(joints[t, 0, 0], joints[t, 0, 2]),
                arrowprops={"arrowstyle": "->", "color": "tab:orange", "lw": 1.2},
            )
        axis.plot([], [], color="tab:orange", label=f"hips' facing (every {every:g} s)")
        if zoom:
            margin = 0.6
            axis.set_xlim(part[:, :, 0].max() + margin, part[:, :, 0].min() - margin)
            axis.set_ylim(part[:, :, 2].min() - margin, part[:, :, 2].max() + margin)
            axis.set_title(f"close-up: {window.start / fps:.1f}-{window.stop / fps:.1f} s", fontsize=10)
        else:
            axis.invert_xaxis()
            axis.set_title("the whole walk, from above", fontsize=10)
        axis.set_aspect("equal")
        axis.set_xlabel("x (m)")
        axis.set_ylabel("z (m)")
        axis.grid(alpha=0.3)
    axes[1].legend(loc="upper right", fontsize=8)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = out.with_suffix(".tmp.png")
    figure.savefig(temporary, dpi=100)
    plt.close(figure)
    os.replace(temporary, out)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", default=str(ROOT / "models" / "default"))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument(
        "--prompts", default="a person walks|someone jogs|an old man walks slowly|a person jogs forward"
    )
    parser.add_argument("--png", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)

    import torch

    from backend.service.engine import Engine

    torch.set_num_threads(args.threads)
    engine = Engine(args.bundle, device="cpu", batching=False)
    started = time.perf_counter()
    report = {"bounds": BOUNDS, "rows": []}
    print(
        f"bounds: pelvis RMS <= {BOUNDS['deviation_m'] * 100:g} cm, facing <= {BOUNDS['facing_deg']:g} deg, "
        f"sliding <= {BOUNDS['sliding_ratio']:g}x the unwarped locked motion's\n"
    )
    print(
        f"{'prompt':24s} {'path':13s} {'RMS cm':>7s} {'facing':>7s} {'slide':>6s} {'unwarped':>8s} {'ratio':>6s} "
        f"{'no-lock':>7s} {'s used/gen':>11s}  pass"
    )
    for p_index, prompt in enumerate(args.prompts.split("|")):
        for name, path in paths().items():
            rows = []
            for seed in range(args.seeds):
                row, result = measure(engine, prompt, path, seed)
                rows.append(row)
                if args.png and p_index == 0 and seed == 0 and name == "S curve":
                    draw(
                        result,
                        path,
                        f"'{prompt}' on the S curve (seed 0, {len(result.joints) / result.fps:.1f} s): "
                        f"pelvis RMS {row['deviation_m'] * 100:.1f} cm from the path, facing "
                        f"{row['facing_deg']:.1f} deg off its tangent,\nplanted-foot sliding "
                        f"{row['sliding']:.3f} m/s ({row['sliding_ratio']:.2f}x the unwarped "
                        f"locked walk)",
                        args.png,
                    )
            mean = {
                key: float(np.mean([r[key] for r in rows]))
                for key in (
                    "deviation_m",
                    "facing_deg",
                    "sliding",
                    "sliding_unwarped",
                    "sliding_warp_unlocked",
                    "seconds_used",
                    "seconds_generated",
                )
            }
            # the seeds' mean sliding over their mean unwarped sliding (a seed whose feet hardly slide
            # unwarped would make a mean of ratios swing on a few mm/s)
            mean["sliding_ratio"] = mean["sliding"] / mean["sliding_unwarped"]
            passed = (
                mean["deviation_m"] <= BOUNDS["deviation_m"]
                and mean["facing_deg"] <= BOUNDS["facing_deg"]
                and mean["sliding_ratio"] <= BOUNDS["sliding_ratio"]
            )
            print(
                f"{prompt:24s} {name:13s} {mean['deviation_m'] * 100:7.1f} {mean['facing_deg']:7.1f} "
                f"{mean['sliding']:6.3f} {mean['sliding_unwarped']:8.3f} {mean['sliding_ratio']:6.2f} "
                f"{mean['sliding_warp_unlocked']:7.3f} "
                f"{mean['seconds_used']:5.1f}/{mean['seconds_generated']:<5.1f}  "
                f"{'yes' if passed else 'NO'}",
                flush=True,
            )
            for r in rows:
                print(
                    f"{'':24s}   seed {r['seed']}: RMS {r['deviation_m'] * 100:.1f} cm, "
                    f"facing {r['facing_deg']:.1f}, "
                    f"sliding {r['sliding']:.3f} vs {r['sliding_unwarped']:.3f} ({r['sliding_ratio']:.2f}x), "
                    f"reached end {r['reached_end']}, speed {r['speed']:.2f} m/s"
                )
            report["rows"].append({"prompt": prompt, "path": name, "mean": mean, "passed": passed, "seeds": rows})
    report["seconds"] = time.perf_counter() - started
    print(f"\n{report['seconds']:.0f} s in all on {args.threads} thread(s)")
    if args.json:
        from training.infra.files import atomic_write_json

        atomic_write_json(args.json, report)
    return report


if __name__ == "__main__":
    main()
