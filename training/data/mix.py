"""Several data sets in the HumanML3D layout merged into one folder the stage trainers read, with a
sampling weight per source.

    write_mix([Source(Path("data/corpus"), 2.0), Source(Path("work/sources/bandai-namco"), 1.0)], out)

The merged folder holds every source's clips under their own ids (a clash is refused), linked
rather than copied where the file system allows; split files joined; generator keys and the
held-out record (heldout.json) carried over; Mean/Std computed anew over the merged train split;
each source's licence files under licences/<source name>/; sources.json saying what came from
where. A weight w repeats a source's train clips w times on average in every epoch
(`weights.json`, read by `HumanML3DReader.clips`): floor(w) copies of each, one more for a
deterministic share w - floor(w) of them. Other splits are never weighted.
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.files import atomic_write_bytes, atomic_write_json, atomic_write_text
from backend.motion.normalize import mean_std
from training.data import staging
from training.data.errors import DataError

SPLITS = ("train", "val", "test", "all")
WEIGHTS_FILE = "weights.json"
SOURCES_FILE = "sources.json"
_CARRIED = staging.LAYOUT


@dataclass(frozen=True)
class Source:
    path: Path
    weight: float = 1.0

    @property
    def name(self) -> str:
        return self.path.name


def parse_source(spec: str) -> Source:
    """'DIR' or 'DIR:WEIGHT' (WEIGHT a positive number)."""
    path, sep, weight = spec.rpartition(":")
    if sep and path:
        try:
            value = float(weight)
        except ValueError:
            return Source(Path(spec))
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"--data {spec}: the weight must be a positive number, got {weight!r}")
        return Source(Path(path), value)
    return Source(Path(spec))


def repeat_count(clip_id: str, weight: float) -> int:
    """How many times a train clip of a source of this weight is listed (deterministic per id)."""
    whole = int(np.floor(weight))
    share = (zlib.crc32(clip_id.encode("utf-8")) & 0xFFFFFFFF) / 2**32
    return whole + (1 if share < weight - whole else 0)


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def _split_ids(root: Path, split: str) -> list[str]:
    path = root / f"{split}.txt"
    if not path.is_file():
        return []
    return [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def write_mix(sources: list[Source], out: str | os.PathLike) -> dict:
    """Merge `sources` into `out` (replaced whole, atomically); returns the record in sources.json."""
    if len({s.path.resolve() for s in sources}) != len(sources):
        raise ValueError("a data folder is given twice")
    if len({s.name for s in sources}) != len(sources):
        raise ValueError("two data folders have the same name; their licences would share a folder")
    out = Path(out)
    partial = staging.begin(out, SOURCES_FILE, "a merged data folder")

    owner: dict[str, str] = {}
    splits: dict[str, list[str]] = {}
    weights: dict[str, int] = {}
    heldout = {"ids": [], "orders": []}
    record = {"sources": []}
    for source in sources:
        root = source.path
        for needed in ("new_joint_vecs", "texts", "train.txt"):
            if not (root / needed).exists():
                raise DataError(f"is not a data folder in the HumanML3D layout (no {needed})", root)
        ids = _split_ids(root, "all") or sorted({i for s in ("train", "val", "test") for i in _split_ids(root, s)})
        for clip_id in ids:
            if clip_id in owner:
                raise DataError(
                    f"clip id {clip_id!r} is also in {owner[clip_id]}; ids must be unique across the merged folders",
                    root,
                )
            owner[clip_id] = str(root)
        for sub in _CARRIED:
            folder = root / sub
            if not folder.is_dir():
                continue
            suffix = ".json" if sub == "keys" else ".txt" if sub == "texts" else ".npy"
            for clip_id in ids:
                path = folder / f"{clip_id}{suffix}"
                if path.is_file():
                    _link_or_copy(path, partial / sub / path.name)
        names = sorted({p.stem for p in root.glob("*.txt")} - {"heldout"})
        for split in names:
            splits.setdefault(split, []).extend(_split_ids(root, split))
        if source.weight != 1.0:
            for clip_id in _split_ids(root, "train"):
                weights[clip_id] = repeat_count(clip_id, source.weight)
        held_path = root / "heldout.json"
        if held_path.is_file():
            held = json.loads(held_path.read_text(encoding="utf-8"))
            heldout["ids"] += held.get("ids", [])
            heldout["orders"] += held.get("orders", [])
            for key, value in held.items():
                if key not in heldout:
                    heldout[key] = value
        licence_dir = partial / "licences" / source.name
        for path in sorted(root.glob("LICENSE*")) + sorted(root.glob("README*")):
            licence_dir.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, licence_dir / path.name)
        record["sources"].append(
            {
                "path": str(root.resolve()),  # the record is read from anywhere (bundle terms)
                "name": source.name,
                "weight": source.weight,
                "clips": {split: len(_split_ids(root, split)) for split in SPLITS},
                "licence_files": sorted(p.name for p in licence_dir.iterdir()) if licence_dir.is_dir() else [],
            }
        )
    for split, ids in splits.items():
        atomic_write_text(partial / f"{split}.txt", "".join(f"{i}\n" for i in ids))
    if heldout["ids"] or heldout["orders"]:
        atomic_write_bytes(partial / "heldout.json", (json.dumps(heldout, indent=1) + "\n").encode())
        atomic_write_text(partial / "heldout.txt", "".join(f"{i}\n" for i in heldout["ids"]))
    atomic_write_json(partial / WEIGHTS_FILE, {"train": weights})
    mean, std = mean_std(np.load(partial / "new_joint_vecs" / f"{i}.npy") for i in splits["train"])
    for name, array in (("Mean.npy", mean), ("Std.npy", std)):
        path = partial / name
        np.save(path, array.astype(np.float32))
    atomic_write_json(partial / SOURCES_FILE, record)
    staging.finish(partial, out)
    return record


def read_weights(root: Path, split: str) -> dict[str, int]:
    """clip id -> how many times it is listed in `split` (only ids listed other than once)."""
    path = Path(root) / WEIGHTS_FILE
    if not path.is_file():
        return {}
    try:
        weights = json.loads(path.read_text(encoding="utf-8")).get(split, {})
    except (json.JSONDecodeError, AttributeError) as error:
        raise DataError(f"not a weights file ({error})", path) from None
    for clip_id, count in weights.items():
        if not isinstance(count, int) or isinstance(count, bool) or count < 0:
            raise DataError(f"the count of {clip_id!r} must be a whole number >= 0, got {count!r}", path)
    return weights
