"""Plausibility measures (backend.motion.plausibility) of real mocap: the reference for generated motion.

Prints, for the 14 CMU clips of cmu_kit14 (HumanML3D layout), every clip's measures and their
[mean, 95% half-width] summary; and for the Bandai Namco dataset-2 walks and runs (originals only,
the M* mirrors skipped) the summary over clips, the median over takes (a take cut into -pN pieces
pools its pieces: the planted speeds for sliding, the frame pairs for skating), the spread of the
skating ratio and a per-style table.

    .venv/bin/python benchmarks/plausibility_real.py [CMU_DIR] [BANDAI_DIR]

CMU_DIR defaults to ../shared/data/cmu_kit14, BANDAI_DIR to ../pipe-data/bandai-namco (both
relative to the repository root); a folder that is absent is skipped with a message.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from backend.motion.plausibility import (  # noqa: E402
    KEYS,
    foot_skating_ratio,
    planted_speeds,
    plausibility,
    summarise,
)

CONTACTS = slice(259, 263)


def _fmt(value) -> str:
    if value is None:
        return "-"
    return f"{value:.2e}" if 0 < abs(value) < 1e-3 else f"{value:.3f}"


def _header() -> str:
    return " ".join(f"{k:>14}" for k in KEYS)


def _row(result: dict) -> str:
    return " ".join(f"{_fmt(result[k]):>14}" for k in KEYS)


def _summary_rows(summary: dict) -> str:
    return "\n".join(f"  {k:<15} {'-' if m is None else f'{_fmt(m)} +- {_fmt(h)}'}" for k, (m, h) in summary.items())


def _load(folder: Path, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    joints = np.load(folder / "new_joints" / f"{name}.npy").astype(np.float64)
    vecs = folder / "new_joint_vecs" / f"{name}.npy"
    contacts = np.load(vecs)[:, CONTACTS] if vecs.is_file() else None
    # new_joints are recovered from new_joint_vecs: as many rows, row t of each is frame t
    if contacts is not None and len(contacts) not in (len(joints), len(joints) - 1):
        contacts = None
    return joints, contacts


def cmu(folder: Path) -> None:
    print(f"== CMU clips ({folder})")
    if not (folder / "new_joints").is_dir():
        print(f"skipped: {folder / 'new_joints'} is absent")
        return
    names = sorted(p.stem for p in (folder / "new_joints").glob("*.npy"))
    results = []
    print(f"{'clip':<12} {_header()}")
    for name in names:
        joints, contacts = _load(folder, name)
        result = plausibility(joints, contacts)
        results.append(result)
        print(f"{name:<12} {_row(result)}")
    sliding = [r["foot_sliding"] for r in results]
    print(f"foot_sliding range {min(sliding):.3f} .. {max(sliding):.3f}, median {np.median(sliding):.3f}")
    print(f"summary over {len(results)} clips [mean, 95% half-width]:")
    print(_summary_rows(summarise(results)))


def _take(name: str) -> str:
    return re.sub(r"-p\d+$", "", name)


def bandai(folder: Path, kind: str) -> None:
    print(f"\n== Bandai Namco dataset-2 {kind} ({folder})")
    joints_dir = folder / "new_joints"
    if not joints_dir.is_dir():
        print(f"skipped: {joints_dir} is absent")
        return
    names = sorted(p.stem for p in joints_dir.glob(f"dataset-2_{kind}_*.npy"))  # mirrors start with M
    if not names:
        print(f"skipped: no dataset-2_{kind}_*.npy in {joints_dir}")
        return
    results = []
    takes: dict[str, dict] = defaultdict(lambda: {"speeds": [], "skating": 0.0, "pairs": 0})
    styles: dict[str, list] = defaultdict(list)
    for name in names:
        joints, contacts = _load(folder, name)
        result = plausibility(joints, contacts)
        results.append(result)
        take = takes[_take(name)]
        take["speeds"].extend(np.concatenate(list(planted_speeds(joints).values())))
        take["skating"] += foot_skating_ratio(joints) * (len(joints) - 1)
        take["pairs"] += len(joints) - 1
        styles[name.split("_")[2]].append(result)
    take_sliding = np.array([np.median(t["speeds"]) for t in takes.values() if t["speeds"]])
    take_skating = np.array([t["skating"] / t["pairs"] for t in takes.values()])
    print(f"{len(names)} clips, {len(takes)} takes")
    print("summary over clips [mean, 95% half-width]:")
    print(_summary_rows(summarise(results)))
    print(
        f"foot_sliding over takes: median {np.median(take_sliding):.4f}, "
        f"p10-p90 {np.percentile(take_sliding, 10):.4f}-{np.percentile(take_sliding, 90):.4f}"
    )
    q = np.percentile(take_skating, [10, 25, 50, 75, 90])
    print(
        f"foot_skating over takes: median {q[2]:.3f}, IQR {q[1]:.3f}-{q[3]:.3f}, p10-p90 {q[0]:.3f}-{q[4]:.3f}, "
        f"range {take_skating.min():.3f}-{take_skating.max():.3f}"
    )
    print(f"{'style':<12} {'clips':>5} {'sliding med':>12} {'skating mean':>13} {'jitter mean':>12}")
    for style, rows in sorted(styles.items()):
        print(
            f"{style:<12} {len(rows):>5} {np.median([r['foot_sliding'] for r in rows]):>12.4f} "
            f"{np.mean([r['foot_skating'] for r in rows]):>13.3f} {np.mean([r['jitter'] for r in rows]):>12.2f}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cmu", nargs="?", type=Path, default=ROOT / ".." / "shared" / "data" / "cmu_kit14")
    parser.add_argument("bandai", nargs="?", type=Path, default=ROOT / ".." / "pipe-data" / "bandai-namco")
    args = parser.parse_args(argv)
    cmu(args.cmu.resolve())
    for kind in ("walk", "run"):
        bandai(args.bandai.resolve(), kind)
    return 0


if __name__ == "__main__":
    sys.exit(main())
