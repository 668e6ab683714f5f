"""The measurements behind `backend.motion.counting`'s thresholds, and how the counter does with them.

    nice -n 19 .venv/bin/python benchmarks/count_thresholds.py [--bandai DIR] [--cmu DIR] [--bundle DIR]
        [--seeds 10]

Sets: the procedural corpus (training.corpus: jumps 1-4 in place and forward, claps 1-6, kicks 1-2
per side, and walks, jogs, runs, squats, waves that do none of these; counts known by construction);
real mocap (the converted Bandai Namco takes, originals and mirrored copies; CMU walks and hops);
and, with --bundle, generated clips of counted prompts at their estimated length and at 6 and 9 s.
Printed:
- per event family, the distributions that separate events from look-alikes: the speed, rise and
  feet gap of airborne pelvis peaks (jumps vs running strides), the closest approach and re-opening
  of the wrists (claps vs waving, walking), the height and forward reach of ankle peaks (kicks vs
  running heels);
- the counter on the corpus (exact-count rate), on real clips without such events (clips with a
  false event), on the real kick take and its mirror, and its agreement with the caption checkers'
  own counts on generated clips.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from backend.motion import counting as c  # noqa: E402

FPS = 20.0


def corpus_clips(seed: int = 0) -> list[tuple[str, dict, np.ndarray]]:
    from training.corpus.actions import Action, Sequence
    from training.corpus.synthesis.composer import synthesize

    rng = np.random.default_rng(seed)
    specs = [
        ("jump", {"direction": d, "count": n}) for d in ("in_place", "forward") for n in (1, 2, 3, 4) for _ in range(5)
    ]
    specs += [("clap", {"count": n}) for n in range(1, 7) for _ in range(4)]
    specs += [("kick", {"side": s, "count": n}) for s in ("left", "right") for n in (1, 2) for _ in range(5)]
    specs += [
        (g, {"direction": "forward", "steps": 8, "speed": v})
        for g in ("walk", "jog", "run")
        for v in ("slow", "normal", "fast")
        for _ in range(2)
    ]
    specs += [("squat", {"style": s, "count": 2}) for s in ("squat", "crouch") for _ in range(3)]
    specs += [("wave", {"side": "both", "count": 3}) for _ in range(3)]
    return [(family, params, synthesize(Sequence((Action(family, params),)), rng).joints) for family, params in specs]


def expected(family: str, params: dict) -> dict:
    out = {"jump": 0, "clap": 0, "left": 0, "right": 0}
    if family in ("jump", "clap"):
        out[family] = params["count"]
    if family == "kick":
        out[params["side"]] = params["count"]
    return out


def measured(joints: np.ndarray) -> dict:
    return {
        "jump": c.count_jumps(joints),
        "clap": c.count_claps(joints),
        "left": c.count_kicks(joints, "left"),
        "right": c.count_kicks(joints, "right"),
    }


def peak_features(joints: np.ndarray) -> dict[str, np.ndarray]:
    """The quantities each rule thresholds, at every candidate peak (before the rule's last tests)."""
    from scipy.signal import find_peaks

    th = c.DEFAULT_THRESHOLDS
    leg = c.leg_length(joints)
    ground = c.ground_height(joints, FPS)
    pelvis = joints[:, c.PELVIS, 1] - ground
    lowest = joints[:, c.FOOT_JOINTS, 1].min(axis=1) - ground
    speed = c.pelvis_speed(joints, FPS) / np.sqrt(c.GRAVITY * leg)
    feet = [joints[:, [a, t], 1].max(axis=1) for a, t in ((c.L_ANKLE, c.L_TOE), (c.R_ANKLE, c.R_TOE))]
    peaks, found = find_peaks(pelvis, prominence=th.jump_prominence_legs * leg, distance=6)
    air = lowest[peaks] > th.jump_lift_legs * leg
    jumps = np.stack([speed[peaks], found["prominences"] / leg, np.abs(feet[0] - feet[1])[peaks] / leg], -1)[air]
    distance = np.linalg.norm(joints[:, c.L_WRIST] - joints[:, c.R_WRIST], axis=-1) / c.shoulder_width(joints)
    minima, found = find_peaks(-distance, prominence=0.05, distance=4)
    claps = np.stack([distance[minima], found["prominences"]], -1)
    kicks = []
    for ankle in (c.L_ANKLE, c.R_ANKLE):
        height = (joints[:, ankle, 1] - ground) / leg
        forward = np.einsum("td,td->t", joints[:, ankle] - joints[:, c.PELVIS], c.hip_forward(joints)) / leg
        tops, _ = find_peaks(height, height=th.kick_height_legs, prominence=th.kick_prominence_legs, distance=8)
        kicks += [(height[t], forward[t], speed[t]) for t in tops]
    return {"jumps": jumps, "claps": claps, "kicks": np.array(kicks).reshape(-1, 3)}


def describe(name: str, clips: list[np.ndarray]) -> None:
    features = [peak_features(j) for j in clips]
    jumps = np.concatenate([f["jumps"] for f in features])
    claps = np.concatenate([f["claps"] for f in features])
    kicks = np.concatenate([f["kicks"] for f in features])

    def q(values):
        return " ".join(f"{v:.2f}" for v in np.percentile(values, [1, 5, 50, 95, 99])) if len(values) else "-"

    print(f"{name} ({len(clips)} clips); percentiles 1/5/50/95/99")
    if len(jumps):
        fast = jumps[jumps[:, 0] >= c.DEFAULT_THRESHOLDS.jump_max_froude_speed]
        print(
            f"  airborne pelvis peaks {len(jumps):5d}: speed / sqrt(g leg) {q(jumps[:, 0])}; "
            f"of the {len(fast)} fast: rise {q(fast[:, 1]) if len(fast) else '-'}, "
            f"feet gap {q(fast[:, 2]) if len(fast) else '-'} (legs)"
        )
    close = claps[claps[:, 0] < 0.6] if len(claps) else claps
    if len(close):
        print(
            f"  wrist minima < 0.6 sw {len(close):5d}: closest {q(close[:, 0])}; re-opening {q(close[:, 1])} "
            f"(shoulder widths)"
        )
    if len(kicks):
        print(
            f"  ankle peaks > {c.DEFAULT_THRESHOLDS.kick_height_legs} leg {len(kicks):5d}: height {q(kicks[:, 0])}; "
            f"forward of the pelvis {q(kicks[:, 1])} (legs); speed {q(kicks[:, 2])}"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--bandai",
        type=Path,
        default=Path(
            os.environ.get(
                "LAMP_BANDAI_CONVERTED", ROOT.parent / "pipe" / "runs" / "pipeline-default" / "sources" / "bandai-namco"
            )
        ),
    )
    parser.add_argument("--cmu", type=Path, default=ROOT.parent / "shared" / "data" / "cmu_kit14")
    parser.add_argument("--bundle", type=Path, default=None)
    parser.add_argument("--seeds", type=int, default=10)
    args = parser.parse_args(argv)

    print("== the procedural corpus (counts known)")
    clips = corpus_clips()
    exact = Counter()
    for family, params, joints in clips:
        exact[family, measured(joints) == expected(family, params)] += 1
    for family in dict.fromkeys(f for f, _, _ in clips):
        total = exact[family, True] + exact[family, False]
        print(f"  {family:6s} counted exactly (all four counters): {exact[family, True]}/{total}")
    describe("corpus jumps", [j for f, _, j in clips if f == "jump"])
    describe("corpus claps", [j for f, _, j in clips if f == "clap"])
    describe("corpus kicks", [j for f, _, j in clips if f == "kick"])
    describe("corpus walks, jogs, runs", [j for f, _, j in clips if f in ("walk", "jog", "run")])

    folder = args.bandai / "new_joints"
    if folder.is_dir():
        print(f"\n== real: Bandai Namco ({folder})")
        groups = {
            "walks": "*_walk_*",
            "walk turns": "*_walk-turn-*",
            "walks back/sideways": "*_walk-[blr]*",
            "runs": "*_run_*",
            "dashes": "*_dash_*",
            "waves": "*_wave-*",
            "raised hands": "*_raise-up-*",
            "bows": "*_bow_*",
            "bye/guide/call/respond": "*_b[y]*",
            "punches, slashes": "*_[ps][ul]*",
        }
        for name, pattern in groups.items():
            files = sorted(folder.glob(pattern))
            if name == "bye/guide/call/respond":
                files = [f for p in ("*_bye*", "*_guide_*", "*_call_*", "*_respond_*") for f in sorted(folder.glob(p))]
            counts = [measured(np.load(f)) for f in files]
            events = {k: sum(m[k] > 0 for m in counts) for k in ("jump", "clap")}
            events["kick"] = sum(m["left"] + m["right"] > 0 for m in counts)
            print(
                f"  {name:24s} {len(files):5d} clips; clips with a jump {events['jump']}, a clap {events['clap']}, "
                f"a kick {events['kick']}"
            )
        for f in sorted(folder.glob("*kick_*")):
            m = measured(np.load(f))
            print(f"  {f.stem}: kicks left {m['left']}, right {m['right']}; jumps {m['jump']}")
        running = sorted(folder.glob("*_run_*")) + sorted(folder.glob("*_dash_*"))
        describe("real runs and dashes", [np.load(f) for f in running])
        describe("real waves", [np.load(f) for f in sorted(folder.glob("*_wave-*"))[::4]])
        describe("real walks", [np.load(f) for f in sorted(folder.glob("*_walk*"))[::4]])
    else:
        print(f"\n(skipped Bandai Namco: {folder} is absent)")
    if (args.cmu / "new_joints").is_dir():
        print(f"\n== real: CMU ({args.cmu})")
        for name in ("CMU_07_03", "CMU_07_05", "CMU_07_11", "CMU_01_01", "CMU_05_16", "CMU_131_03"):
            m = measured(np.load(args.cmu / "new_joints" / f"{name}.npy"))
            print(f"  {name}: {m}")

    if args.bundle:
        import torch

        from backend.motion.skeleton import T2M
        from backend.service.engine import Engine
        from training.eval.caption_checks import DEFAULT_THRESHOLDS, Measurements, _check_jump, parse_caption

        torch.set_num_threads(1)
        engine = Engine(args.bundle, device="cpu", batching=False)
        prompts = (
            "a person jumps twice",
            "a person claps three times",
            "a person kicks once with the left leg",
            "a person jumps once",
            "a person kicks twice with the right leg",
            "a person claps twice",
        )
        agree, generated = Counter(), []
        for prompt in prompts:
            for seconds in (None, 6.0, 9.0):
                generated += [
                    s.joints.astype(np.float64)
                    for s in engine.generate([prompt], seconds=seconds, seed=0, samples=args.seeds)[0].samples
                ]
        for joints in generated:
            m, mine = Measurements(joints, T2M, FPS, DEFAULT_THRESHOLDS), measured(joints)
            agree["jump", mine["jump"] == _check_jump(m, parse_caption("a person jumps")[0])[1]["jumps"]] += 1
            agree["clap", mine["clap"] == m.clap_count] += 1
            agree["kick", mine["left"] == m.kick_count("left") and mine["right"] == m.kick_count("right")] += 1
        print(f"\n== generated ({args.bundle}: {len(generated)} clips of counted prompts at their estimate, 6 s, 9 s)")
        for family in ("jump", "clap", "kick"):
            print(f"  same {family} count as the caption checkers: {agree[family, True]}/{len(generated)}")
        describe("generated", generated)


if __name__ == "__main__":
    main()
