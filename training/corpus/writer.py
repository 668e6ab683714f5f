"""Write the embedded corpus in HumanML3D's on-disk layout.

    DIR/
      new_joint_vecs/<id>.npy   (T-1, D) float32   features_from_joints of the synthesized joints
      new_joints/<id>.npy       (T-1, J, 3) float32 joints_from_features of those features
                                                      (as HumanML3D: recovered, same length)
      texts/<id>.txt            one caption a line: "caption#word/POS word/POS ...#0.0#0.0"
      keys/<id>.json            the generator key: actions (families, params), segments,
                                planted-foot intervals, seed, mirror flag, captions; frame
                                numbers count the synthesized joints, whose first T-1 frames
                                new_joints holds (after HumanML3D's floor/origin/facing)
      Mean.npy, Std.npy         (D,) HumanML3D's grouped statistics over the train split
      train.txt val.txt test.txt all.txt
      heldout.json heldout.txt  what is held out of train and the ids it affects
      corpus.json               manifest with counts and summary stats: written last

Ids: base motions are "000000".."N-1" (six digits); each has a left-right mirrored copy
"M<id>" (HumanML3D's M-files): joints mirrored and processed again
(`mirrored_features_from_joints`), captions mirrored (`mirror_caption`), key mirrored
(`mirror_sequence`, left/right feet swapped). A motion and its mirror always share a split.

Held out (only in test): a listed share of the possible composition orders (ordered family
pairs and triples) and listed parameter values (`HeldOutConfig`). The test split is every motion
that touches the held-out list plus a random share of the others; val is another random share;
the rest is train. So train never holds a held-out order or value, and every test metric sees
them.

Determinism: motion i is generated from `SeedSequence(seed, spawn_key=(i,))` (exactly the i-th
child of `SeedSequence(seed).spawn`), whatever the number of workers, so a seed gives the same
bytes. Writing is atomic: everything goes into DIR.partial, each file via a temporary file and
os.replace, corpus.json last, then DIR.partial is renamed to DIR.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from backend.files import atomic_write_bytes
from backend.motion.features import features_from_joints, joints_from_features
from backend.motion.mirror import mirrored_features_from_joints
from backend.motion.normalize import mean_std
from backend.motion.skeleton import get_skeleton
from training.corpus import actions as act
from training.corpus.captions import captions_for, mirror_caption, mirror_sequence, pos_tokens

CORPUS_FORMAT_VERSION = 1
PARTIAL_SUFFIX = ".partial"
_PARTIAL_MARKER = ".lamp-corpus-partial"  # marks a DIR.partial this module may delete


@dataclass(frozen=True)
class HeldOutConfig:
    """What train never sees. Values must be in `actions.param_space()`."""

    order_share: float = 0.10  # share of possible ordered pairs and of ordered triples held out
    # (family, parameter, value): a jump count, a clap count, and a step count of every gait.
    values: tuple[tuple[str, str, Any], ...] = (
        ("jump", "count", 3),
        ("clap", "count", 5),
        ("walk", "steps", 7),
        ("jog", "steps", 7),
        ("run", "steps", 7),
    )


@dataclass(frozen=True)
class CorpusConfig:
    motions: int = 1000  # base motions; with mirrors the corpus holds twice as many clips
    seed: int = 0
    skeleton: str = "t2m"
    workers: int = 2
    val_share: float = 0.05  # of the motions not held out
    test_share: float = 0.05  # of the motions not held out (on top of every held-out motion)
    held_out: HeldOutConfig = field(default_factory=HeldOutConfig)

    def validate(self) -> None:
        if self.motions < 1:
            raise ValueError(f"motions must be at least 1, got {self.motions}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")
        get_skeleton(self.skeleton)
        if not (0 <= self.val_share and 0 <= self.test_share and self.val_share + self.test_share < 1):
            raise ValueError("val_share and test_share must be non-negative and sum to less than 1")
        space = act.param_space()
        for family, name, value in self.held_out.values:
            if family not in space or name not in space[family] or value not in space[family][name]:
                raise ValueError(f"held-out value {family}.{name}={value!r} is not in the parameter space")


# --- held-out plan -------------------------------------------------------------------------------


def possible_orders(length: int) -> list[tuple[str, ...]]:
    """Every composition order `sample_sequence` can draw: no family twice in a row and no
    "stand" at either end of a composition."""
    orders = []
    for order in itertools.product(act.FAMILIES, repeat=length):
        if any(a == b for a, b in zip(order, order[1:])):
            continue
        if "stand" in (order[0], order[-1]):
            continue
        orders.append(order)
    return orders


def held_out_orders(seed: int, share: float) -> list[tuple[str, ...]]:
    """A share (rounded up) of the ordered pairs and of the ordered triples, drawn from `seed`."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2**31 - 1,)))
    chosen: list[tuple[str, ...]] = []
    for length in (2, 3):
        orders = possible_orders(length)
        k = int(np.ceil(share * len(orders)))
        picks = rng.choice(len(orders), size=k, replace=False)
        chosen.extend(orders[i] for i in sorted(picks))
    return chosen


def held_out_reasons(
    sequence: act.Sequence, orders: set[tuple[str, ...]], values: Iterable[tuple[str, str, Any]]
) -> list[str]:
    """Why a sequence is held out (empty: it is not)."""
    reasons = []
    if len(sequence.actions) > 1 and sequence.families in orders:
        reasons.append("order " + ">".join(sequence.families))
    for a in sequence.actions:
        for family, name, value in values:
            if a.family == family and a.get(name) == value:
                reasons.append(f"value {family}.{name}={value}")
    return reasons


# --- one motion ----------------------------------------------------------------------------------


def motion_id(index: int) -> str:
    return f"{index:06d}"


def text_line(caption: str) -> str:
    """HumanML3D text line for a whole-clip caption."""
    if "#" in caption or "\n" in caption:
        raise ValueError(f"caption may not contain '#' or a newline: {caption!r}")
    return f"{caption}#{' '.join(pos_tokens(caption))}#0.0#0.0"


def _npy_bytes(array: np.ndarray) -> bytes:
    import io

    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _json_bytes(data: Any) -> bytes:
    return (json.dumps(data, indent=1, sort_keys=True) + "\n").encode()


def _mirror_contacts(contacts: dict) -> dict:
    return {"left": contacts.get("right", []), "right": contacts.get("left", [])}


def _intervals(contacts: dict) -> dict:
    return {side: [[int(a), int(b)] for a, b in contacts.get(side, [])] for side in ("left", "right")}


@dataclass(frozen=True)
class _Job:
    index: int
    seed: int
    skeleton: str
    out: str
    orders: tuple[tuple[str, ...], ...]
    values: tuple[tuple[str, str, Any], ...]


def make_motion(job: _Job) -> dict:
    """Generate, process and write motion `job.index` and its mirror; return its summary."""
    from training.corpus.actions import sample_sequence, synthesize

    seed_seq = np.random.SeedSequence(job.seed, spawn_key=(job.index,))
    # Separate streams, so that e.g. a change of the captions leaves the motions as they were.
    seq_seed, synth_seed, caption_seed, split_seed = seed_seq.spawn(4)
    sequence = sample_sequence(np.random.default_rng(seq_seed))
    motion = synthesize(sequence, np.random.default_rng(synth_seed), job.skeleton)
    joints = np.asarray(motion.joints, dtype=np.float64)
    captions = captions_for(sequence, np.random.default_rng(caption_seed))
    split_draw = float(np.random.default_rng(split_seed).random())

    out = Path(job.out)
    base_id = motion_id(job.index)
    features = features_from_joints(joints, job.skeleton).astype(np.float32)
    mirrored = mirrored_features_from_joints(joints, job.skeleton).astype(np.float32)
    key = motion.key()
    common = {
        "index": job.index,
        "seed": job.seed,
        "spawn_key": [job.index],
        "format_version": CORPUS_FORMAT_VERSION,
        "joint_frames": int(joints.shape[0]),
        "feature_frames": int(features.shape[0]),
    }
    records = (
        (
            base_id,
            features,
            captions,
            {**key, **common, "id": base_id, "mirrored": False, "contacts": _intervals(motion.contacts)},
        ),
        (
            "M" + base_id,
            mirrored,
            [mirror_caption(c) for c in captions],
            {
                **key,
                **common,
                "id": "M" + base_id,
                "mirrored": True,
                "mirror_of": base_id,
                "actions": mirror_sequence(sequence).key(),
                "contacts": _intervals(_mirror_contacts(motion.contacts)),
            },
        ),
    )
    for clip_id, feats, texts, record in records:
        recovered = joints_from_features(feats.astype(np.float64), job.skeleton).astype(np.float32)
        # No fsync per file: everything goes into the staging folder, renamed into place at the end.
        atomic_write_bytes(out / "new_joint_vecs" / f"{clip_id}.npy", _npy_bytes(feats), fsync=False)
        atomic_write_bytes(out / "new_joints" / f"{clip_id}.npy", _npy_bytes(recovered), fsync=False)
        atomic_write_bytes(
            out / "texts" / f"{clip_id}.txt", ("\n".join(text_line(t) for t in texts) + "\n").encode(), fsync=False
        )
        record["captions"] = texts
        atomic_write_bytes(out / "keys" / f"{clip_id}.json", _json_bytes(record), fsync=False)
    reasons = held_out_reasons(sequence, set(job.orders), job.values)
    return {
        "index": job.index,
        "id": base_id,
        "families": list(sequence.families),
        "held_out": reasons,
        "split_draw": split_draw,
        "feature_frames": int(features.shape[0]),
        "num_captions": len(captions),
    }


# --- the whole corpus ----------------------------------------------------------------------------


def assign_split(summary: dict, config: CorpusConfig) -> str:
    if summary["held_out"]:
        return "test"
    u = summary["split_draw"]
    if u < config.val_share:
        return "val"
    if u < config.val_share + config.test_share:
        return "test"
    return "train"


def _prepare_partial(out: Path, overwrite: bool) -> Path:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty (pass overwrite to replace it)")
        if not (out / "corpus.json").is_file():
            # never delete a folder we did not write
            raise FileExistsError(f"{out} is not a corpus (no corpus.json); refusing to replace it")
    partial = out.with_name(out.name + PARTIAL_SUFFIX)
    if partial.exists():
        if not (partial / _PARTIAL_MARKER).exists():
            raise FileExistsError(f"{partial} exists and was not made by the corpus writer; remove it")
        shutil.rmtree(partial)
    for sub in ("new_joint_vecs", "new_joints", "texts", "keys"):
        (partial / sub).mkdir(parents=True)
    (partial / _PARTIAL_MARKER).write_text("incomplete corpus; safe to delete\n")
    return partial


def write_corpus(out: str | os.PathLike, config: CorpusConfig, overwrite: bool = False, progress: bool = False) -> dict:
    """Generate and write the corpus to `out`; returns the manifest (also in corpus.json)."""
    config.validate()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = _prepare_partial(out, overwrite)
    orders = held_out_orders(config.seed, config.held_out.order_share)
    jobs = [
        _Job(i, config.seed, config.skeleton, str(partial), tuple(orders), tuple(config.held_out.values))
        for i in range(config.motions)
    ]
    summaries = _run_jobs(jobs, config.workers, progress)
    summaries.sort(key=lambda s: s["index"])

    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for s in summaries:
        s["split"] = assign_split(s, config)
        splits[s["split"]].extend([s["id"], "M" + s["id"]])
    for name, ids in splits.items():
        atomic_write_bytes(partial / f"{name}.txt", ("\n".join(ids) + "\n" if ids else "").encode())
    all_ids = [i for s in summaries for i in (s["id"], "M" + s["id"])]
    atomic_write_bytes(partial / "all.txt", ("\n".join(all_ids) + "\n").encode())

    stats_ids = splits["train"] or all_ids  # a corpus too small for a train split still gets stats
    mean, std = mean_std((np.load(partial / "new_joint_vecs" / f"{i}.npy") for i in stats_ids), config.skeleton)
    atomic_write_bytes(partial / "Mean.npy", _npy_bytes(mean.astype(np.float32)))
    atomic_write_bytes(partial / "Std.npy", _npy_bytes(std.astype(np.float32)))

    held_ids = [i for s in summaries if s["held_out"] for i in (s["id"], "M" + s["id"])]
    held = {
        "rule": "a motion whose composition order is listed, or with any listed parameter value, is in test only",
        "order_share": config.held_out.order_share,
        "orders": [list(o) for o in orders],
        "values": [{"family": f, "param": n, "value": v} for f, n, v in config.held_out.values],
        "ids": held_ids,
        "reasons": {s["id"]: s["held_out"] for s in summaries if s["held_out"]},
    }
    atomic_write_bytes(partial / "heldout.json", _json_bytes(held))
    atomic_write_bytes(partial / "heldout.txt", ("\n".join(held_ids) + "\n" if held_ids else "").encode())

    manifest = _manifest(config, summaries, splits, held_ids, stats_ids is splits["train"])
    (partial / _PARTIAL_MARKER).unlink()
    atomic_write_bytes(partial / "corpus.json", _json_bytes(manifest))
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return manifest


def _run_jobs(jobs: list[_Job], workers: int, progress: bool) -> list[dict]:
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="motion", desc="corpus")
    results = []
    try:
        if workers == 1 or len(jobs) == 1:
            for job in jobs:
                results.append(make_motion(job))
                if bar:
                    bar.update()
        else:
            method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            with multiprocessing.get_context(method).Pool(workers) as pool:
                for summary in pool.imap_unordered(make_motion, jobs, chunksize=8):
                    results.append(summary)
                    if bar:
                        bar.update()
    finally:
        if bar:
            bar.close()
    return results


def _manifest(
    config: CorpusConfig, summaries: list[dict], splits: dict, held_ids: list[str], stats_from_train: bool
) -> dict:
    skel = get_skeleton(config.skeleton)
    frames = np.array([s["feature_frames"] for s in summaries])
    family_counts: dict[str, int] = {}
    length_counts = {"1": 0, "2": 0, "3": 0}
    for s in summaries:
        length_counts[str(len(s["families"]))] += 1
        for f in s["families"]:
            family_counts[f] = family_counts.get(f, 0) + 1
    return {
        "format": "humanml3d",
        "generator": "lamp-blender embedded corpus",
        "version": CORPUS_FORMAT_VERSION,
        "seed": config.seed,
        "skeleton": skel.name,
        "fps": skel.fps,
        "feature_dim": skel.feature_dim,
        "num_joints": skel.num_joints,
        "unit": skel.unit,
        "config": {k: v for k, v in asdict(config).items() if k != "workers"},
        "base_motions": len(summaries),
        "clips": 2 * len(summaries),
        "mirrored": True,
        "splits": {name: len(ids) for name, ids in splits.items()},
        "held_out_clips": len(held_ids),
        "stats_split": "train" if stats_from_train else "all",
        "captions": int(sum(2 * s["num_captions"] for s in summaries)),
        "feature_frames": {
            "total": int(2 * frames.sum()),
            "min": int(frames.min()),
            "max": int(frames.max()),
            "mean": round(float(frames.mean()), 3),
        },
        "seconds": {
            "min": round(float(frames.min() + 1) / skel.fps, 3),
            "max": round(float(frames.max() + 1) / skel.fps, 3),
        },
        "actions_per_motion": length_counts,
        "family_counts": dict(sorted(family_counts.items())),
    }


def read_manifest(directory: str | os.PathLike) -> dict:
    """corpus.json of a complete corpus; a clear error when it is missing (incomplete corpus)."""
    path = Path(directory) / "corpus.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; {directory} is not a complete corpus")
    return json.loads(path.read_text())
