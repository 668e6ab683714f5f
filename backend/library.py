"""Motion libraries: embedded motions with captions on disk, searched by text or by example motion.

A library is a directory:

    manifest.json        format version, the bundle hash the embeddings were made with, dims,
                         the similarity, item count, and the generation folder that holds the data
    motions/             motions added without a source file of their own (<id>.npy)
    gen-000007/
        embeddings.npy   (N, D) float32, LaMP's pooled motion embeddings (normalised mean of the
                         normalised per-query embeddings)
        items.jsonl      one JSON object a line: id, source, frames, fps, captions, tags

Scores are the cosine of the query's embedding (a text embedding, or an example motion's pooled
embedding) with each item's pooled embedding, every item scored exactly: one (N, D) x (D,)
product. Pooled similarity is one of Stage 2's evaluation similarities, within 2 points of
max-over-queries R@1 on our test set for the LaMP run the README reports, at a 49th of the memory
traffic (issue #7: under 50 ms at 100k items, where an exact max-over-queries scan of N x 49 x 256
took 444 ms). It is a property of the trained run, not of the model: an earlier, shorter LaMP run
scored 0.11 pooled against 0.41 max-over-queries (strict text-to-motion R@1, 290 test clips).

Format 1 libraries stored the (N, Q, D) per-query embeddings for max-over-queries. `Library.open`
refuses them (LegacyLibraryError); `open_library` upgrades them: with the bundle they were made
with, by pooling the stored queries exactly as the model pools them (no source motion needed),
with any other bundle by re-embedding every source motion.

Writes are atomic: a new generation folder is written in full, then manifest.json is replaced
(os.replace) to point at it, then older generations are deleted. A crash at any moment leaves
manifest.json pointing at a complete generation. Writers take an flock on `.lock`.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from backend.files import atomic_save_npy, atomic_write_json, new_directory_mode
from backend.text_checks import encoding_problem

FORMAT_VERSION = 2
LEGACY_FORMAT_VERSION = 1  # (N, Q, D) per-query embeddings, max-over-queries search
MANIFEST = "manifest.json"
EMBEDDINGS = "embeddings.npy"
ITEMS = "items.jsonl"
LOCK = ".lock"
MOTIONS = "motions"  # motions added without a file of their own
SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
SIMILARITY = "pooled_cosine"
GENERATION = re.compile(r"^gen-(\d{6})$")
EMBED_BATCH = 32


class LibraryError(ValueError):
    """A library is missing, damaged, or cannot be used with this bundle."""


class LibraryExistsError(LibraryError):
    """A library was to be created where one already is."""


class UnknownIdsError(LibraryError):
    """Ids to remove that the library does not hold."""


class LegacyLibraryError(LibraryError):
    """A library in the older (format 1) layout: `open_library` upgrades it."""


@dataclass(frozen=True)
class Item:
    id: str
    source: str  # absolute path of a .npy holding features (T, F) or joints (T, J, 3), or of a .bvh
    frames: int
    fps: float
    captions: list[str] = field(default_factory=list)
    tags: list[str] = field(default_factory=list)
    start: int = 0  # the item's frames [start, end) of its source, at `fps` (a piece of a long take)
    end: int | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass(frozen=True)
class Hit:
    id: str
    score: float
    caption: str
    captions: list[str]
    source: str


def read_humanml3d_captions(path: Path) -> list[str]:
    """The caption field of each `caption#tokens#start#end` line of a texts/<id>.txt file."""
    captions = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            captions.append(line.split("#", 1)[0].strip())
    return [c for c in captions if c]


def humanml3d_items(data_dir: str | os.PathLike, split: str | None = None, fps: float = 20.0) -> list[Item]:
    """Items for every clip of a HumanML3D-layout folder (new_joint_vecs/, texts/), or of one split."""
    data_dir = Path(data_dir).resolve()
    vectors = data_dir / "new_joint_vecs"
    if not vectors.is_dir():
        raise LibraryError(f"{data_dir} is not a HumanML3D-layout folder (no new_joint_vecs/)")
    if split is not None:
        split_file = data_dir / f"{split}.txt"
        if not split_file.is_file():
            raise LibraryError(f"{split_file}: split file not found")
        ids = [line.strip() for line in split_file.read_text(encoding="utf-8").splitlines() if line.strip()]
    else:
        ids = sorted(p.stem for p in vectors.glob("*.npy"))
    items = []
    for clip_id in ids:
        source = vectors / f"{clip_id}.npy"
        if not source.is_file():
            raise LibraryError(f"{source}: listed in the split but missing")
        frames = int(np.load(source, mmap_mode="r", allow_pickle=False).shape[0])
        text_file = data_dir / "texts" / f"{clip_id}.txt"
        captions = read_humanml3d_captions(text_file) if text_file.is_file() else []
        items.append(Item(id=clip_id, source=str(source), frames=frames, fps=fps, captions=captions))
    if not items:
        raise LibraryError(f"{data_dir}: no clips found")
    return items


def load_item_motion(item: Item) -> np.ndarray:
    """The motion of an item: its .npy as stored, or its BVH file's joints at the item's rate, cut
    to the item's frames. OSError or ValueError (BVHError) when the source cannot be read."""
    if item.source.lower().endswith(".bvh"):
        from backend.motion.bvh_read import read_bvh_joints

        motion = read_bvh_joints(item.source, item.fps)
    else:
        motion = np.load(item.source, allow_pickle=False)
    return motion[item.start:item.end] if (item.start or item.end is not None) else motion


def _safe_id(text: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.") or "take"
    return cleaned if cleaned[0].isalnum() else "m" + cleaned


def bvh_items(folder: str | os.PathLike, fps: float = 20.0, max_frames: int = 196) -> list[Item]:
    """Items for every BVH file under `folder` (searched recursively, in sorted order), referenced in
    place; a take longer than `max_frames` becomes equal pieces with their frame ranges. A file no
    joint map fits is refused, naming it and the joints it lacks."""
    from backend.motion.bvh_read import BVHError, piece_ranges, read_bvh_joints

    folder = Path(folder).resolve()
    paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
    if not paths:
        raise LibraryError(f"{folder}: no .bvh files found")
    items: list[Item] = []
    taken: set[str] = set()
    for path in paths:
        try:
            joints = read_bvh_joints(path, fps)
        except BVHError as error:
            raise LibraryError(str(error)) from None
        if len(joints) < 2:
            raise LibraryError(f"{path}: has {len(joints)} frame at {fps:g} fps; a motion needs at least 2")
        ranges = piece_ranges(len(joints), max_frames)
        stem = _safe_id(str(path.relative_to(folder).with_suffix("")))[:110]
        for index, (start, end) in enumerate(ranges):
            item_id = stem if len(ranges) == 1 else f"{stem}-p{index + 1}"
            base, number = item_id, 2
            while item_id in taken:
                item_id, number = f"{base}-{number}", number + 1
            taken.add(item_id)
            seconds = f"{start / fps:.2f}-{(end - 1) / fps:.2f}s"
            items.append(Item(id=item_id, source=str(path), frames=end - start, fps=fps,
                              tags=[f"file:{path.relative_to(folder)}", f"time:{seconds}"], start=start, end=end))
    return items


def build_from_bvh_folder(folder: str | os.PathLike, path: str | os.PathLike, engine, replace: bool = False,
                          beams: int | None = None, progress=None) -> Library:
    """Index a folder of BVH files: each take (or piece) captioned by the bundle's captioner (when it
    has one) and embedded by LaMP, so it is searchable by text and by example motion."""
    items = bvh_items(folder, fps=engine.bundle.fps, max_frames=engine.max_frames)
    captioned: list[Item] = [] if "m2t" in engine.bundle.stages else list(items)  # no captioner: none
    for start in range(len(captioned), len(items), EMBED_BATCH):
        batch = items[start:start + EMBED_BATCH]
        captions = engine.caption([load_item_motion(item) for item in batch], beams=beams)
        captioned += [Item(**{**asdict(item), "captions": [caption]}) for item, caption in zip(batch, captions)]
        if progress is not None:
            progress(len(captioned), len(items))
    path = Path(path)
    if (path / MANIFEST).exists():
        if not replace:
            raise LibraryError(f"{path} already holds a library; pass --replace to rebuild it")
        embeddings = _embed_items(engine, captioned)
        with _writer_lock(path):
            _commit(path, engine.bundle.hash, engine.bundle.skeleton, embeddings, captioned)
        return Library.open(path)
    return create_library(path, engine, captioned)


def _refuse_known_ids(library: "Library", ids: Sequence[str]) -> None:
    clash = sorted(set(ids) & set(library.ids))
    if clash:
        raise LibraryError(f"ids already in the library: {clash[:5]}")


def pool_queries(queries: np.ndarray) -> np.ndarray:
    """(N, Q, D) normalised per-query embeddings -> (N, D) float32 pooled embeddings: the normalised
    mean over queries, as LampModel.motion_features pools them."""
    mean = np.asarray(queries, dtype=np.float32).mean(axis=1)
    return (mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _embed_arrays(engine, motions: Sequence[np.ndarray]) -> np.ndarray:
    """(N, D) float32 pooled embeddings of motions (joints or features), in batches."""
    parts = [engine.embed_motion(list(motions[start:start + EMBED_BATCH]), pooled=True)
             for start in range(0, len(motions), EMBED_BATCH)]
    if not parts:
        return np.zeros((0, engine.bundle.manifest["dims"]["embedding"]), dtype=np.float32)
    return np.concatenate(parts).astype(np.float32)


def _embed_items(engine, items: Sequence[Item]) -> np.ndarray:
    """(N, D) float32 pooled embeddings of the items' source motions, read a batch at a time."""
    parts = []
    for start in range(0, len(items), EMBED_BATCH):
        motions = []
        for item in items[start:start + EMBED_BATCH]:
            try:
                motions.append(load_item_motion(item))
            except (OSError, ValueError) as error:
                raise LibraryError(f"item {item.id!r}: cannot read its motion {item.source} ({error})") from None
        parts.append(_embed_arrays(engine, motions))
    return np.concatenate(parts) if parts else _embed_arrays(engine, [])


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def _writer_lock(path: Path):
    path.mkdir(parents=True, exist_ok=True)
    with open(path / LOCK, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _generations(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir() if p.is_dir() and GENERATION.match(p.name))


def _commit(path: Path, bundle_hash: str, skeleton: str, embeddings: np.ndarray, items: Sequence[Item]) -> None:
    """Write a complete new generation, point manifest.json at it, then drop the older ones."""
    if embeddings.ndim != 2 or embeddings.shape[0] != len(items):
        raise LibraryError(f"embeddings {embeddings.shape} do not match {len(items)} items")
    ids = [item.id for item in items]
    if len(set(ids)) != len(ids):
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        raise LibraryError(f"duplicate item ids: {duplicates[:5]}")
    existing = _generations(path)
    number = int(GENERATION.match(existing[-1]).group(1)) + 1 if existing else 1
    name = f"gen-{number:06d}"
    staging = Path(tempfile.mkdtemp(dir=path, prefix=f".{name}.", suffix=".partial"))
    try:
        os.chmod(staging, new_directory_mode())
        with open(staging / EMBEDDINGS, "wb") as handle:
            np.save(handle, np.ascontiguousarray(embeddings, dtype=np.float32))
            handle.flush()
            os.fsync(handle.fileno())
        with open(staging / ITEMS, "w", encoding="utf-8") as handle:
            handle.write("".join(item.to_json() + "\n" for item in items))
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(staging, path / name)
        _fsync_dir(path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    atomic_write_json(path / MANIFEST, {
        "format_version": FORMAT_VERSION, "bundle_hash": bundle_hash, "skeleton": skeleton,
        "similarity": SIMILARITY, "count": len(items), "generation": name,
        "dims": {"embedding": int(embeddings.shape[1])},
    })
    # Older generations and leftovers of crashed writers are no longer referenced. The previous
    # generation stays one commit longer: a reader that read the manifest just before this commit
    # is still opening it (writers hold the lock; readers do not).
    keep = {name, *existing[-1:]}
    for entry in path.iterdir():
        if entry.name not in keep and entry.is_dir() and (GENERATION.match(entry.name) or entry.name.endswith(".partial")):
            shutil.rmtree(entry, ignore_errors=True)


def _read_generation(path: Path, expected_version: int, attempts: int = 5) -> tuple[dict, np.ndarray, list[Item]]:
    """(manifest, embeddings memory-mapped, items) of the generation manifest.json points at. A
    generation that vanished while it was read (writers committed meanwhile) is read again from
    the new manifest."""
    for attempt in range(attempts):
        try:
            return _read_generation_once(path, expected_version)
        except _GenerationGone as gone:
            if attempt == attempts - 1:
                raise LibraryError(str(gone)) from None
    raise AssertionError("unreachable")


class _GenerationGone(Exception):
    pass


def _read_generation_once(path: Path, expected_version: int) -> tuple[dict, np.ndarray, list[Item]]:
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise LibraryError(f"{path} is not a motion library (no {MANIFEST})")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise LibraryError(f"{manifest_path}: not valid JSON ({error})") from None
    version = manifest.get("format_version")
    if version != expected_version:
        if version == LEGACY_FORMAT_VERSION:
            raise LegacyLibraryError(f"{manifest_path}: format_version 1 (per-query embeddings); open it with "
                                     "open_library() (the service and the command line do) to upgrade it")
        raise LibraryError(f"{manifest_path}: unknown format_version {version!r}")
    data = path / str(manifest.get("generation"))
    try:
        embeddings = np.load(data / EMBEDDINGS, mmap_mode="r", allow_pickle=False)
        lines = (data / ITEMS).read_text(encoding="utf-8").splitlines()
        items = [Item(**json.loads(line)) for line in lines if line.strip()]
    except FileNotFoundError as error:
        message = f"{path}: generation {manifest.get('generation')} is incomplete ({error.filename})"
        try:
            moved_on = json.loads(manifest_path.read_text(encoding="utf-8")).get("generation") != manifest.get("generation")
        except (OSError, ValueError):
            moved_on = False
        if moved_on:
            raise _GenerationGone(message) from None
        raise LibraryError(message) from None
    except (ValueError, TypeError) as error:
        raise LibraryError(f"{data}: damaged library data ({error})") from None
    if embeddings.shape[:1] != (len(items),) or len(items) != manifest.get("count"):
        raise LibraryError(f"{data}: {embeddings.shape} embeddings for {len(items)} items "
                           f"(manifest count {manifest.get('count')})")
    return manifest, embeddings, items


class Library:
    """One generation of a library, loaded (embeddings memory-mapped)."""

    def __init__(self, path: Path, manifest: dict, embeddings: np.ndarray, items: list[Item]):
        self.path = path
        self.manifest = manifest
        self.embeddings = embeddings  # (N, D) pooled, normalised
        self.items = items


    # -- opening ------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike) -> "Library":
        path = Path(path)
        manifest, embeddings, items = _read_generation(path, FORMAT_VERSION)
        if embeddings.ndim != 2 or embeddings.shape[1] != manifest.get("dims", {}).get("embedding"):
            raise LibraryError(f"{path / str(manifest.get('generation'))}: embeddings {embeddings.shape}, expected "
                               f"(N, {manifest.get('dims', {}).get('embedding')})")
        return cls(path, manifest, embeddings, items)

    @property
    def bundle_hash(self) -> str:
        return self.manifest["bundle_hash"]

    def __len__(self) -> int:
        return len(self.items)

    @property
    def ids(self) -> list[str]:
        return [item.id for item in self.items]

    # -- searching ----------------------------------------------------------------------------
    def scores(self, query: np.ndarray) -> np.ndarray:
        """(D,) normalised query embedding -> (N,) float32 cosine with every item's pooled embedding."""
        query = np.asarray(query, dtype=np.float32)
        if query.shape != (self.embeddings.shape[1],):
            raise ValueError(f"query embedding must have shape ({self.embeddings.shape[1]},); got {query.shape}")
        if len(self.embeddings) == 0:
            return np.zeros(0, dtype=np.float32)
        return self.embeddings @ query

    def best(self, query: np.ndarray, k: int) -> list[Hit]:
        """The k items with the highest score for `query` (D,), best first (ties: file order)."""
        if k < 1:
            raise ValueError(f"k must be >= 1; got {k}")
        scores = self.scores(query)
        if len(scores) == 0:
            return []
        count = min(k, len(scores))
        rows = np.argpartition(-scores, count - 1)[:count] if count < len(scores) else np.arange(len(scores))
        # ties at the k-th score: take every tied item, then order by (score desc, file order)
        tied = np.flatnonzero(scores == scores[rows].min())
        rows = np.union1d(rows, tied)
        rows = rows[np.lexsort((rows, -scores[rows]))][:k]
        return [Hit(id=self.items[int(r)].id, score=float(scores[r]),
                    caption=self.items[int(r)].captions[0] if self.items[int(r)].captions else "",
                    captions=list(self.items[int(r)].captions), source=self.items[int(r)].source) for r in rows]

    def search_text(self, engine, text: str, k: int = 5) -> list[Hit]:
        self._check_bundle(engine)
        return self.best(engine.embed_text([text])[0], k)

    def search_motion(self, engine, motion: np.ndarray, k: int = 5) -> list[Hit]:
        """Joints (T, J, 3) or features (T, F) -> the k most similar items."""
        self._check_bundle(engine)
        return self.best(engine.embed_motion([motion], pooled=True)[0], k)

    def _check_bundle(self, engine) -> None:
        if engine.bundle.hash != self.bundle_hash:
            raise LibraryError(f"{self.path} was embedded with another bundle; open it with open_library() to re-embed")

    # -- changing (each returns the new, committed library) -------------------------------------
    def add(self, engine, items: Sequence[Item]) -> "Library":
        self._check_bundle(engine)
        _refuse_known_ids(self, [item.id for item in items])
        embeddings = _embed_items(engine, items)
        with _writer_lock(self.path):
            current = Library.open(self.path)  # another writer may have committed meanwhile
            current._check_bundle(engine)
            _refuse_known_ids(current, [item.id for item in items])
            _commit(self.path, current.bundle_hash, current.manifest["skeleton"],
                    np.concatenate([np.asarray(current.embeddings), embeddings]), current.items + list(items))
        return Library.open(self.path)

    def add_motions(self, engine, motions: Sequence[tuple[str, np.ndarray, list[str], list[str]]]) -> "Library":
        """Add (id, joints or features, captions, tags) motions that have no file of their own (e.g.
        posted by Blender): each is kept as motions/<id>.npy inside the library, for re-embedding.

        Ids are checked (safe names, unique, not yet in the library) before any file is written, and
        again under the writer lock, so a refused id never touches the motion file of the item that
        already holds it."""
        self._check_bundle(engine)
        ids = [item_id for item_id, _, _, _ in motions]
        for item_id in ids:
            if not isinstance(item_id, str) or not SAFE_ID.match(item_id):
                raise LibraryError(f"id {item_id!r}: use letters, digits, '_', '-' and '.' (at most 128)")
        repeated = sorted({i for i in ids if ids.count(i) > 1})
        if repeated:
            raise LibraryError(f"ids given more than once: {repeated[:5]}")
        for item_id, _, captions, tags in motions:  # stored texts must be writable back out as UTF-8
            for kind, texts in (("caption", captions), ("tag", tags)):
                for text in texts:
                    problem = (encoding_problem(text) if isinstance(text, str)
                               else f"must be a string; got {type(text).__name__}")
                    if problem is not None:
                        raise LibraryError(f"id {item_id!r}: a {kind} {problem}")
        _refuse_known_ids(Library.open(self.path), ids)
        arrays = [np.asarray(motion, dtype=np.float32) for _, motion, _, _ in motions]
        embeddings = _embed_arrays(engine, arrays)  # slow: outside the lock
        folder = self.path / MOTIONS
        folder.mkdir(exist_ok=True)
        items = [Item(id=item_id, source=str((folder / f"{item_id}.npy").resolve()), frames=int(array.shape[0]),
                      fps=engine.bundle.fps, captions=list(captions), tags=list(tags))
                 for (item_id, _, captions, tags), array in zip(motions, arrays)]
        with _writer_lock(self.path):
            current = Library.open(self.path)  # another writer may have committed meanwhile
            current._check_bundle(engine)
            _refuse_known_ids(current, ids)
            written = []
            try:
                for item, array in zip(items, arrays):
                    written.append(atomic_save_npy(item.source, array))
                _commit(self.path, current.bundle_hash, current.manifest["skeleton"],
                        np.concatenate([np.asarray(current.embeddings), embeddings]), current.items + items)
            except BaseException:
                for file in written:  # new ids only (checked above): nothing else refers to them
                    file.unlink(missing_ok=True)
                raise
        return Library.open(self.path)

    def remove(self, ids: Iterable[str]) -> "Library":
        wanted = set(ids)
        with _writer_lock(self.path):
            current = Library.open(self.path)
            unknown = sorted(wanted - set(current.ids))
            if unknown:
                raise UnknownIdsError(f"ids not in the library: {unknown[:5]}")
            keep = [i for i, item in enumerate(current.items) if item.id not in wanted]
            _commit(self.path, current.bundle_hash, current.manifest["skeleton"],
                    np.asarray(current.embeddings)[keep], [current.items[i] for i in keep])
            # motions the library holds itself go once the commit no longer references them
            for item in current.items:
                source = Path(item.source)
                if item.id in wanted and source.parent == (self.path / MOTIONS).resolve():
                    source.unlink(missing_ok=True)
        return Library.open(self.path)

    def reembed(self, engine) -> "Library":
        """Embed every item again with `engine`'s bundle (its sources must still exist)."""
        missing = [item for item in self.items if not Path(item.source).is_file()]
        if missing:
            raise LibraryError(
                f"{self.path} was made with bundle {self.bundle_hash[:12]} and cannot be re-embedded with "
                f"{engine.bundle.hash[:12]}: {len(missing)} source motion(s) are gone, e.g. {missing[0].source}; "
                "rebuild it with `python -m backend index`"
            )
        embeddings = _embed_items(engine, self.items)
        with _writer_lock(self.path):
            _commit(self.path, engine.bundle.hash, engine.bundle.skeleton, embeddings, self.items)
        return Library.open(self.path)


def create_library(path: str | os.PathLike, engine, items: Sequence[Item]) -> Library:
    """A new library at `path` (refused if one is there) holding `items`."""
    path = Path(path)
    refusal = f"{path} already holds a library; add to it or remove it first"
    if (path / MANIFEST).exists():
        raise LibraryExistsError(refusal)
    embeddings = _embed_items(engine, items)
    with _writer_lock(path):
        if (path / MANIFEST).exists():  # another writer created it while we embedded
            raise LibraryExistsError(refusal)
        _commit(path, engine.bundle.hash, engine.bundle.skeleton, embeddings, items)
    return Library.open(path)


def build_from_humanml3d(data_dir: str | os.PathLike, path: str | os.PathLike, engine,
                         split: str | None = None, replace: bool = False) -> Library:
    """Index a HumanML3D-layout folder; `replace` swaps an existing library's content atomically."""
    items = humanml3d_items(data_dir, split, fps=engine.bundle.fps)
    path = Path(path)
    if (path / MANIFEST).exists():
        if not replace:
            raise LibraryError(f"{path} already holds a library; pass --replace to rebuild it")
        embeddings = _embed_items(engine, items)
        with _writer_lock(path):
            _commit(path, engine.bundle.hash, engine.bundle.skeleton, embeddings, items)
        return Library.open(path)
    return create_library(path, engine, items)


def upgrade_legacy_library(path: str | os.PathLike, engine) -> Library:
    """Rewrite a format 1 library (per-query embeddings) as the current format, for `engine`."""
    path = Path(path)
    with _writer_lock(path):
        try:
            return Library.open(path)  # another process upgraded it meanwhile
        except LegacyLibraryError:
            pass
        manifest, queries, items = _read_generation(path, LEGACY_FORMAT_VERSION)
        if queries.ndim != 3:
            raise LibraryError(f"{path / str(manifest.get('generation'))}: format 1 embeddings must be (N, Q, D); "
                               f"got {queries.shape}")
        if manifest.get("bundle_hash") == engine.bundle.hash:
            # the pooled embedding is a function of the stored queries: exact, and needs no source
            _commit(path, engine.bundle.hash, engine.bundle.skeleton, pool_queries(queries), items)
            return Library.open(path)
    # made with another bundle: embed again (outside the lock, as any re-embedding)
    legacy = Library(path, {**manifest, "bundle_hash": manifest.get("bundle_hash", "")},
                     np.zeros((len(items), 0), dtype=np.float32), items)
    return legacy.reembed(engine)


def open_library(path: str | os.PathLike, engine) -> Library:
    """Open a library for `engine`'s bundle: a format 1 library is upgraded, and one made with
    another bundle is re-embedded first."""
    try:
        library = Library.open(path)
    except LegacyLibraryError:
        library = upgrade_legacy_library(path, engine)
    if library.bundle_hash != engine.bundle.hash:
        library = library.reembed(engine)
    return library
