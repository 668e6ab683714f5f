"""The measurements behind `backend.motion.foot_lock.planted_contacts`' thresholds.

On real mocap in HumanML3D layout (new_joints + new_joint_vecs: the converted Bandai Namco takes,
originals only, every 4th walk, every 2nd run, every 20th other take; the 14 CMU clips of
cmu_kit14), per set:
- how high real feet standing still sit (a joint with its channel on and under 0.1 m/s horizontally
  and vertically) above their local floor (the lowest within +-0.5 s) and above the clip's floor
  (its own lowest in the clip);
- how fast real feet that are on and down (within the height threshold of the local floor) move;
- what the rule plants, how many still flat feet it keeps, how many of its plants are 1-2 frames,
  and what locking them does (sliding before -> after, drift, pelvis drop).
With --bundle, the same rule and its variants on generated walks ("a person walks forward", 6 s,
seeds 0..N-1): the channels as given, ankle OR toe down, ankle AND toe down, other speeds.

    .venv/bin/python benchmarks/planted_contacts_real.py [--cmu DIR] [--bandai DIR] [--bundle DIR] [--walks 16]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from backend.motion import foot_lock as fl  # noqa: E402
from backend.motion.plausibility import planted_foot_sliding  # noqa: E402

CONTACTS = slice(259, 263)
FPS = 20.0


def _load(folder: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    joints = np.load(folder / "new_joints" / f"{name}.npy").astype(np.float64)
    contacts = np.load(folder / "new_joint_vecs" / f"{name}.npy")[:, CONTACTS].astype(np.float64)
    return joints, contacts[: len(joints)]


def real_sets(cmu: Path, bandai: Path) -> dict[str, list[tuple[Path, str]]]:
    sets: dict[str, list[tuple[Path, str]]] = {}
    if (bandai / "new_joints").is_dir():
        names = sorted(p.stem for p in (bandai / "new_joints").glob("*.npy") if not p.stem.startswith("M"))
        runs = [n for n in names if "_run_" in n or "_dash_" in n]
        walks = [n for n in names if "_walk" in n]
        other = [n for n in names if n not in set(runs) | set(walks)]
        sets.update(
            {
                "Bandai walks": [(bandai, n) for n in walks[::4]],
                "Bandai runs": [(bandai, n) for n in runs[::2]],
                "Bandai other": [(bandai, n) for n in other[::20]],
            }
        )
    else:
        print(f"skipped Bandai Namco: {bandai / 'new_joints'} is absent")
    if (cmu / "new_joints").is_dir():
        names = sorted(p.stem for p in (cmu / "new_joints").glob("*.npy"))
        sets.update(
            {
                "CMU walks": [(cmu, n) for n in names if n.startswith("CMU_07")],
                "CMU other": [(cmu, n) for n in names if not n.startswith("CMU_07")],
            }
        )
    else:
        print(f"skipped CMU: {cmu / 'new_joints'} is absent")
    return sets


def _still_and_heights(joints: np.ndarray, contacts: np.ndarray):
    """(T, 4) still joints, their height above the local floor, above the clip's floor, horizontal speed."""
    from scipy.ndimage import minimum_filter1d

    feet = list(fl.CHANNEL_JOINTS)
    y = joints[:, feet, 1]
    window = int(round(fl.FLOOR_WINDOW_S * FPS))
    local = y - minimum_filter1d(y, size=2 * window + 1, axis=0, mode="nearest")
    clip = y - y.min(axis=0)
    step = np.diff(joints[:, feet], axis=0)
    horizontal = np.linalg.norm(step[..., [0, 2]], axis=-1) * FPS
    vertical = np.abs(step[..., 1]) * FPS
    horizontal, vertical = (np.concatenate([v, v[-1:]]) for v in (horizontal, vertical))
    on = fl.contact_rows(contacts, len(joints)) > 0.5
    return on & (horizontal < 0.1) & (vertical < 0.1), local, clip, horizontal, on


def _lock_row(joints: np.ndarray, contacts: np.ndarray) -> tuple:
    lock = fl.foot_lock(joints, contacts)
    drop = joints[:, 0, 1] - lock.joints[:, 0, 1]
    return (
        fl.planted_mask(contacts, len(joints)).mean(),
        planted_foot_sliding(joints),
        planted_foot_sliding(lock.joints),
        lock.max_drift,
        lock.max_pelvis_drop,
        float((drop > 0.02).mean()),
    )


def _lock_line(rows: list[tuple]) -> str:
    r = np.array(rows, dtype=np.float64)
    return (
        f"planted {r[:, 0].mean():.3f} of frames | sliding {np.nanmedian(r[:, 1]):.3f} -> {np.nanmedian(r[:, 2]):.3f} m/s "
        f"| max drift {np.nanmax(r[:, 3]) * 100:.1f} cm | pelvis drop median {np.median(r[:, 4]) * 100:.1f}, "
        f"max {r[:, 4].max() * 100:.1f} cm, > 2 cm on {r[:, 5].mean():.3f} of frames"
    )


def real(sets: dict) -> None:
    print(
        f"rule: channel on, within {fl.PLANTED_HEIGHT * 100:g} cm of the local floor (+-{fl.FLOOR_WINDOW_S:g} s), "
        f"under {fl.PLANTED_SPEED:g} m/s; ankle AND toe; at least {fl.MIN_PLANT_FRAMES} frames"
    )
    for label, items in sets.items():
        still, local, clip, speed, down, kept, flat = [], [], [], [], [], [], []
        short = plants = 0
        rows = {1: [], fl.MIN_PLANT_FRAMES: []}
        for folder, name in items:
            joints, contacts = _load(folder, name)
            s, lo, cl, v, on = _still_and_heights(joints, contacts)
            still.append(s), local.append(lo), clip.append(cl), speed.append(v)
            down.append(on & (lo <= fl.PLANTED_HEIGHT))
            planted = fl.planted_contacts(joints, contacts, FPS)[:, [0, 2]] > 0.5
            still_flat = s[:, [0, 2]] & s[:, [1, 3]]
            kept.append((planted & still_flat).sum()), flat.append(still_flat.sum())
            single = fl.planted_contacts(joints, contacts, FPS, min_frames=1)
            for f in (0, 2):
                lengths = [b - a + 1 for a, b in fl.runs(single[:, f] > 0.5)]
                plants += len(lengths)
                short += sum(n < fl.MIN_PLANT_FRAMES for n in lengths)
            for min_frames in rows:
                rows[min_frames].append(
                    _lock_row(joints, fl.planted_contacts(joints, contacts, FPS, min_frames=min_frames))
                )
        still, local, clip, speed, down = (np.concatenate(a) for a in (still, local, clip, speed, down))
        print(f"\n== {label}: {len(items)} clips, {len(still)} frames")
        print(
            f"  still joints above their local floor: p95 {np.percentile(local[still], 95) * 100:.1f}, "
            f"p99 {np.percentile(local[still], 99) * 100:.1f} cm; above the clip's floor: "
            f"p95 {np.percentile(clip[still], 95) * 100:.1f}, p99 {np.percentile(clip[still], 99) * 100:.1f} cm"
        )
        print(
            f"  joints on and down: horizontal speed p50 {np.percentile(speed[down], 50):.3f}, "
            f"p90 {np.percentile(speed[down], 90):.3f}, p95 {np.percentile(speed[down], 95):.3f} m/s"
        )
        print(
            f"  the rule keeps {sum(kept) / max(sum(flat), 1):.3f} of the still flat feet; "
            f"{short / max(plants, 1):.3f} of its plants are under {fl.MIN_PLANT_FRAMES} frames"
        )
        for min_frames, r in rows.items():
            print(f"  locked, plants of >= {min_frames} frames: {_lock_line(r)}")


def generated(bundle: Path, walks: int) -> None:
    from backend.generation import decoded_contacts, generate_features, to_clips
    from backend.motion.skeleton_fit import fit_to_skeleton
    from backend.service.engine import Engine

    engine = Engine(bundle, device="cpu", batching=False)
    # the decoded clips, as Engine.generate(seconds=6, samples=walks) decodes them before finishing them
    guidance, iterations = engine._settings(None, None)  # the bundle's
    raw = generate_features(
        engine._generation_models(),
        ["a person walks forward"] * walks,
        [120] * walks,
        list(range(walks)),
        guidance=guidance,
        iterations=iterations,
    )
    clips = [
        (fit_to_skeleton(j.astype(np.float64)).joints, decoded_contacts(f).astype(np.float64))
        for f, j in to_clips(raw, engine._normalizer, engine.bundle.skeleton)
    ]
    print(f"\n== {walks} generated walks ({bundle}, bundle {engine.bundle.hash[:12]}), fitted, then locked on:")
    heights = np.concatenate([_still_and_heights(j, c)[1][fl.contact_rows(c, len(j)) > 0.5] for j, c in clips])
    print(f"  channel-on joints above their local floor: p95 {np.percentile(heights, 95) * 100:.1f} cm")

    def either(j, c, **kw):
        down = fl.joints_down(j, c, FPS, **kw)
        return down.astype(np.float64)

    variants = {
        "the channels as given": lambda j, c: c,
        "ankle OR toe down (the lock's own OR)": lambda j, c: either(j, c),
        "ankle AND toe down, any length": lambda j, c: fl.planted_contacts(j, c, FPS, min_frames=1),
        f"ankle AND toe down, speed {fl.PLANTED_SPEED:g} (the rule)": lambda j, c: fl.planted_contacts(j, c, FPS),
        "the rule at 0.2 m/s": lambda j, c: fl.planted_contacts(j, c, FPS, speed=0.2),
        "the rule at 0.4 m/s": lambda j, c: fl.planted_contacts(j, c, FPS, speed=0.4),
        "the rule at 0.5 m/s": lambda j, c: fl.planted_contacts(j, c, FPS, speed=0.5),
        "the rule at 0.6 m/s": lambda j, c: fl.planted_contacts(j, c, FPS, speed=0.6),
        "the rule at 3 cm": lambda j, c: fl.planted_contacts(j, c, FPS, height=0.03),
    }
    for label, make in variants.items():
        print(f"  {label:42s} {_lock_line([_lock_row(j, make(j, c)) for j, c in clips])}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cmu", type=Path, default=ROOT / ".." / "shared" / "data" / "cmu_kit14")
    parser.add_argument("--bandai", type=Path, default=ROOT / ".." / "pipe-data" / "bandai-namco")
    parser.add_argument("--bundle", type=Path, help="also measure generated walks of this bundle")
    parser.add_argument("--walks", type=int, default=16)
    args = parser.parse_args(argv)
    real(real_sets(args.cmu.resolve(), args.bandai.resolve()))
    if args.bundle is not None:
        generated(args.bundle, args.walks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
