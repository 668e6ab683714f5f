"""The Bandai Namco Research Motion Dataset converted to the HumanML3D layout, with captions and splits.

    python -m training data bandai-namco --source DIR --out DIR

DIR is the authors' public repository (or its archive extracted): dataset/Bandai-Namco-Research-
Motiondataset-{1,2}/data/*.bvh with a .json of label indices beside each. Each take is read
(`backend.motion.bvh_read`), resampled to 20 fps, mapped onto the 22 t2m joints, and put through
HumanML3D's processing; a take longer than 9.8 s is cut into equal pieces of at most 9.8 s, one
shorter than 2 s holds its last pose to 2 s (the raise-hand takes last 0.9-5.6 s), and one shorter
than 1 s is left out. Every piece has a left-right mirrored copy ("M" + id), as HumanML3D has, in
the same split.

What is measured, never assumed, on every take: the side (the wrist that rises, against the
label's hand), the direction of travel along the first frame's facing (forward, backward), and
the turn of a walk-turn take; the manifest records every check and the converter fails if a
labelled take disagrees with its label.

Splits: test holds about 10% of set 2's takes per (content, style) pair and of set 1's per
content, plus every take of three pairs kept out of training entirely (HELD_OUT_PAIRS, also
listed in test_heldout.txt); val about 5% the same way; the rest is train. Deterministic for its
seed. Terms: CC BY-NC 4.0; the source LICENSE travels with the output.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.files import atomic_write_bytes, atomic_write_text
from backend.motion.bvh_read import piece_ranges, read_bvh, resample, smpl_joints
from backend.motion.features import joints_from_features, process_joints
from backend.motion.joint_maps import BANDAI_NAMCO
from backend.motion.mirror import mirrored_features_from_joints
from backend.motion.normalize import mean_std
from backend.motion.skeleton import get_skeleton
from training.data import staging
from training.data.real_captions import canonical_style, captions_for_take

SETS = ("Bandai-Namco-Research-Motiondataset-1", "Bandai-Namco-Research-Motiondataset-2")
FORMAT_VERSION = 1
FPS = 20.0
MAX_FRAMES = 196  # features per piece: HumanML3D's 9.8 s
MIN_FRAMES = 40  # 2 s, the t2m reader's minimum
MIN_TAKE_SECONDS = 1.0
HELD_OUT_PAIRS = (("run", "elderly"), ("raise-up-left-hand", "youthful"), ("walk-turn-right", "masculine"))
TEST_SHARE, VAL_SHARE = 0.10, 0.05
RISE_THRESHOLD_M = 0.25  # a wrist this far above its hanging height counts as raised
_NAME = re.compile(r"^dataset-(\d)_([a-z-]+)_([a-z-]+)_(\d+)$")
MANIFEST = "bandai_namco.json"


class SourceError(ValueError):
    """The source folder is not the Bandai Namco data set (named with what is missing)."""


@dataclass(frozen=True)
class Take:
    path: Path
    set_number: int
    label: str  # the content label as published, e.g. "wave-left-hand"
    style: str
    number: str

    @property
    def stem(self) -> str:
        return self.path.stem

    @property
    def content(self) -> str:
        """The content without its side: wave, raise, dance, bye (bye and byebye), or the label itself."""
        if self.label == "byebye":
            return "bye"
        for prefix, content in (("wave-", "wave"), ("raise-up-", "raise"), ("dance-", "dance")):
            if self.label.startswith(prefix):
                return content
        return self.label

    @property
    def labelled_side(self) -> str | None:
        for side in ("left", "right", "both"):
            if self.label.endswith(f"-{side}-hand") or self.label.endswith(f"-{side}-hands"):
                return side
        return None


def find_takes(source: str | os.PathLike) -> list[Take]:
    """Every take of both sets under `source`, sorted; a SourceError names what is missing."""
    root = Path(source)
    if not root.is_dir():
        raise SourceError(f"{root}: no such folder")
    takes: list[Take] = []
    for name in SETS:
        data = root / "dataset" / name / "data"
        if not data.is_dir():
            raise SourceError(
                f"{root}: not the Bandai Namco Research Motion Dataset (no dataset/{name}/data; "
                "give the folder of the authors' repository or of the extracted archive)"
            )
        for path in sorted(data.glob("*.bvh")):
            match = _NAME.match(path.stem)
            if not match:
                raise SourceError(f"{path}: not a take of the data set (names are dataset-N_content_style_id.bvh)")
            takes.append(Take(path, int(match[1]), match[2], match[3], match[4]))
    if not takes:
        raise SourceError(f"{root}: the data set's folders hold no .bvh files")
    return takes


def measure(joints: np.ndarray) -> dict:
    """Side and direction measurements of processed joints (T, 22, 3), facing +Z at frame 0, +X left."""
    # how far each wrist comes above where it would hang straight down from its shoulder (a take
    # may begin with the hands already up, so not from the first frame)
    bones = get_skeleton("t2m").bone_lengths
    hang = np.array([bones[18] + bones[20], bones[19] + bones[21]])
    rise = (joints[:, [20, 21], 1] - joints[:, [16, 17], 1]).max(axis=0) + hang
    left, right = float(rise[0]), float(rise[1])
    if max(left, right) < RISE_THRESHOLD_M:
        side = None
    elif left > 2 * right:
        side = "left"
    elif right > 2 * left:
        side = "right"
    else:
        side = "both"
    travel = joints[-1, 0] - joints[0, 0]
    early = joints[min(30, len(joints) - 1), 0] - joints[0, 0]  # the first 1.5 s, before a turn takes over
    across = (joints[:, 2] - joints[:, 1]) + (joints[:, 17] - joints[:, 16])
    forward = np.cross([0.0, 1.0, 0.0], across)
    yaw = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    turn = float(np.degrees(yaw[-1] - yaw[0]))  # + is a turn to the left; may pass 180
    return {
        "left_wrist_rise": round(left, 3),
        "right_wrist_rise": round(right, 3),
        "side": side,
        "forward_m": round(float(travel[2]), 3),
        "early_forward_m": round(float(early[2]), 3),
        "leftward_m": round(float(travel[0]), 3),
        "turn_deg": round(turn, 1),
    }


def measured_label(take: Take, measured: dict) -> str:
    """The content label the motion shows: a walk-turn take turning the other way than its label
    says (a few takes do) is relabelled by its measured turn; every other label stays."""
    if take.label in ("walk-turn-left", "walk-turn-right") and abs(measured["turn_deg"]) >= 45:
        return "walk-turn-left" if measured["turn_deg"] > 0 else "walk-turn-right"
    return take.label


def label_agreement(label: str, side: str | None, measured: dict) -> str | None:
    """None when the measurements agree with a content label (and its labelled side), else what disagrees."""
    if side is not None and measured["side"] != side:
        return f"labelled {side} hand, measured {measured['side']}"
    if label in ("walk", "run", "dash", "walk-left", "walk-right") and measured["forward_m"] <= 0.5:
        return f"labelled {label}, travels {measured['forward_m']} m forward"
    if label in ("walk-turn-left", "walk-turn-right") and measured["early_forward_m"] <= 0.3:
        return f"labelled {label}, travels {measured['early_forward_m']} m forward in its first 1.5 s"
    if label == "walk-back" and measured["forward_m"] >= -0.5:
        return f"labelled walk-back, travels {measured['forward_m']} m forward"
    if label == "walk-turn-left" and measured["turn_deg"] < 45:
        return f"labelled walk-turn-left, turns {measured['turn_deg']} degrees"
    if label == "walk-turn-right" and measured["turn_deg"] > -45:
        return f"labelled walk-turn-right, turns {measured['turn_deg']} degrees"
    if label in ("walk-left", "walk-right"):
        sideways = measured["leftward_m"] if label == "walk-left" else -measured["leftward_m"]
        if sideways <= 0.5:
            return f"labelled {label}, moves {sideways} m to that side"
    return None


def mirror_content(content: str) -> str:
    return content.replace("left", "\0").replace("right", "left").replace("\0", "right")


def pieces(frames: int) -> list[tuple[int, int]]:
    """[start, end) joint-frame ranges cutting a take into equal pieces of at most MAX_FRAMES features."""
    return piece_ranges(frames, MAX_FRAMES)


def _text_lines(captions: list[str]) -> bytes:
    from training.corpus.writer import text_line

    return ("\n".join(text_line(c) for c in captions) + "\n").encode()


def convert_take(job: tuple[Take, str, int]) -> dict:
    """Read, measure, cut, process and write one take (and its mirror); return its record."""
    from training.corpus.captions import mirror_caption

    take, out, seed = job
    out_dir = Path(out)
    clip = read_bvh(take.path, unit="cm")
    raw = resample(smpl_joints(clip, BANDAI_NAMCO), clip.fps, FPS)
    seconds = (len(raw) - 1) / FPS
    record = {
        "take": take.stem,
        "set": take.set_number,
        "label": take.label,
        "style": take.style,
        "seconds": round(seconds, 3),
        "pieces": [],
    }
    if seconds < MIN_TAKE_SECONDS:
        record["left_out"] = f"shorter than {MIN_TAKE_SECONDS:g} s"
        return record
    whole = process_joints(raw).positions
    measured = measure(whole)
    record["measured"] = measured
    label = measured_label(take, measured)
    if label != take.label:
        record["relabelled"] = label
    record["disagreement"] = label_agreement(label, take.labelled_side, measured)
    content = label if take.content == take.label else take.content
    side = take.labelled_side or (measured["side"] if content in ("bye", "guide", "respond") else None)
    rng = np.random.default_rng([seed, take.set_number, int(take.number), sum(map(ord, take.label + take.style))])
    ranges = pieces(len(raw))
    for index, (start, end) in enumerate(ranges):
        joints = raw[start:end]
        held = max(0, MIN_FRAMES + 1 - len(joints))
        if held:
            joints = np.concatenate([joints, np.repeat(joints[-1:], held, axis=0)])
        piece_id = take.stem if len(ranges) == 1 else f"{take.stem}-p{index + 1}"
        captions = captions_for_take(content, take.style, side, rng)
        mirror_side = {"left": "right", "right": "left"}.get(side or "", side)
        key_params = {"style": canonical_style(take.style), "label_style": take.style, "set": take.set_number}
        for clip_id, features, texts, this_side, mirrored in (
            (piece_id, process_joints(joints).features, captions, side, False),
            (
                "M" + piece_id,
                mirrored_features_from_joints(joints),
                [mirror_caption(c) for c in captions],
                mirror_side,
                True,
            ),
        ):
            features = features.astype(np.float32)
            recovered = joints_from_features(features.astype(np.float64)).astype(np.float32)
            atomic_write_bytes(out_dir / "new_joint_vecs" / f"{clip_id}.npy", staging.npy_bytes(features), fsync=False)
            atomic_write_bytes(out_dir / "new_joints" / f"{clip_id}.npy", staging.npy_bytes(recovered), fsync=False)
            atomic_write_bytes(out_dir / "texts" / f"{clip_id}.txt", _text_lines(texts), fsync=False)
            shown = mirror_content(label) if mirrored else label
            family = mirror_content(content) if mirrored else content
            key = {
                "actions": [
                    {"family": f"bandai:{family}", "params": {**key_params, "side": this_side, "label": shown}}
                ],
                "captions": texts,
                "source": "bandai-namco",
                "take": take.stem,
                "mirrored": mirrored,
                "seconds": [round(start / FPS, 3), round((end - 1) / FPS, 3)],
                "held_frames": held,
            }
            atomic_write_bytes(
                out_dir / "keys" / f"{clip_id}.json",
                (json.dumps(key, indent=1, sort_keys=True) + "\n").encode(),
                fsync=False,
            )
            record["pieces"].append(clip_id)
    return record


def assign_splits(takes: list[Take], seed: int) -> dict[str, str]:
    """take stem -> train, val or test (see the module docstring)."""
    strata: dict[tuple, list[Take]] = {}
    for take in takes:
        key = (take.set_number, take.label) + ((take.style,) if take.set_number == 2 else ())
        strata.setdefault(key, []).append(take)
    held = set(HELD_OUT_PAIRS)
    split: dict[str, str] = {}
    rng = np.random.default_rng(seed)
    for key in sorted(strata):
        members = sorted(strata[key], key=lambda t: t.stem)
        if key[0] == 2 and (key[1], key[2]) in held:
            split.update({t.stem: "test" for t in members})
            continue
        order = rng.permutation(len(members))
        n_test = int(round(TEST_SHARE * len(members))) if len(members) >= 3 else 0
        n_val = int(round(VAL_SHARE * len(members))) if len(members) >= 10 else 0
        for rank, index in enumerate(order):
            split[members[index].stem] = "test" if rank < n_test else "val" if rank < n_test + n_val else "train"
    return split


def convert(
    source: str | os.PathLike,
    out: str | os.PathLike,
    *,
    seed: int = 0,
    workers: int | None = None,
    progress: bool = False,
) -> dict:
    """Convert the data set at `source` into `out` (written whole, atomically); returns the manifest."""
    takes = find_takes(source)
    out = Path(out)
    partial = staging.begin(out, MANIFEST, "a converted Bandai Namco folder")

    jobs = [(take, str(partial), seed) for take in takes]
    workers = workers or min(4, os.cpu_count() or 1)
    records: list[dict] = []
    from tqdm import tqdm

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        results = pool.imap(convert_take, jobs, chunksize=8)
        for record in tqdm(results, total=len(jobs), desc="bandai-namco", unit="take", disable=not progress):
            records.append(record)
    disagreements = [f"{r['take']}: {r['disagreement']}" for r in records if r.get("disagreement")]
    if disagreements:
        staging.abandon(partial)
        raise SourceError(f"{len(disagreements)} takes disagree with their labels: " + "; ".join(disagreements[:5]))

    split_of = assign_splits(takes, seed)
    ids: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    held_ids: list[str] = []
    held = set(HELD_OUT_PAIRS)
    for record in records:
        split = split_of[record["take"]]
        ids[split].extend(record["pieces"])
        if record["set"] == 2 and (record["label"], record["style"]) in held:  # by the published label
            held_ids.extend(record["pieces"])
    for name, members in [*ids.items(), ("all", [i for r in records for i in r["pieces"]]), ("test_heldout", held_ids)]:
        atomic_write_text(partial / f"{name}.txt", "".join(f"{i}\n" for i in members))
    mean, std = mean_std(np.load(partial / "new_joint_vecs" / f"{i}.npy") for i in ids["train"])
    atomic_write_bytes(partial / "Mean.npy", staging.npy_bytes(mean.astype(np.float32)))
    atomic_write_bytes(partial / "Std.npy", staging.npy_bytes(std.astype(np.float32)))
    licences = []
    for name in SETS:
        licence = Path(source) / "dataset" / name / "LICENSE"
        if licence.is_file():
            shutil.copyfile(licence, partial / f"LICENSE-{name}")
            licences.append(f"LICENSE-{name}")
    atomic_write_text(partial / "README.md", README_TEXT)
    manifest = {
        "format_version": FORMAT_VERSION,
        "source": "Bandai Namco Research Motion Dataset",
        "seed": seed,
        "licence": "CC BY-NC 4.0",
        "licence_files": licences,
        "fps": FPS,
        "takes": len(records),
        "left_out": {r["take"]: r["left_out"] for r in records if r.get("left_out")},
        "clips": {split: len(members) for split, members in ids.items()},
        "held_out_pairs": [list(p) for p in HELD_OUT_PAIRS],
        "checks": {
            "takes_checked": sum(1 for r in records if "measured" in r),
            "disagreements": 0,
            "relabelled": {r["take"]: r["relabelled"] for r in records if r.get("relabelled")},
        },
        "records": records,
    }
    atomic_write_bytes(partial / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
    staging.finish(partial, out)
    return manifest


README_TEXT = """# Bandai Namco Research Motion Dataset, converted

Converted by LaMP for Blender (`python -m training data bandai-namco`) from the Bandai Namco
Research Motion Dataset, Bandai Namco Research Inc., CC BY-NC 4.0 (the LICENSE files here).
Paper: Kobayashi, Liao, Inoue, Yojima, Takahashi, Motion Capture Dataset for Practical Use of
AI-based Motion Editing and Stylization, arXiv 2306.08861, 2023.

Changes: joint positions resampled from 30 to 20 fps, mapped onto the 22-joint SMPL order,
retargeted onto HumanML3D's skeleton and processed into its 263-dim features; takes longer than
9.8 s cut into pieces, shorter than 2 s held at their last pose to 2 s; mirrored copies (M ids);
captions written from the content and style labels. Non-commercial use only, with attribution.
"""
