"""Motion libraries: embedded motions with captions on disk, searched by text or by example motion.

A library is a directory:

    manifest.json        format version, the bundle hash the embeddings were made with, dims,
                         the similarity, item count, the generation folder that holds the data,
                         and the indexed root (the folder `backend index DIR` indexed, or null)
    motions/             motions added through the API (<id>.npy): copies held by the library
    gen-000007/
        embeddings.npy   (N, D) float32, LaMP's pooled motion embeddings (normalised mean of the
                         normalised per-query embeddings)
        items.jsonl      one JSON object a line: id, source, base, frames, fps, captions, tags,
                         start, end

Where an item's motion is: `source` is a relative path, inside the library folder itself
(`"base": "library"`, the copies under motions/) or inside the indexed root (`"base": "root"`,
indexed files referenced in place). A source that resolves outside its base (`..`, an absolute
path, a symbolic link pointing out) is refused, and the generation must be a `gen-NNNNNN` folder of
the library itself. The root is recorded both as an absolute path and relative to the library,
so a library copied or moved together with its root keeps working, and a library moved alone still
finds the root where it was; when neither is there, reading a motion says which root is missing.
Searching needs no source: only fetching a motion or re-embedding does.

Scores are the cosine of the query's embedding (a text embedding, or an example motion's pooled
embedding) with each item's pooled embedding, every item scored exactly: one (N, D) x (D,)
product. Pooled similarity is one of Stage 2's evaluation similarities, within 2 points of
max-over-queries R@1 on our test set for the default bundle's LaMP run (its evaluation/retrieval.json),
at a 49th of the memory traffic (issue #7: under 50 ms at 100k items, where an exact max-over-queries
scan of N x 49 x 256 took 444 ms). It is a property of the trained run, not of the model: an earlier, shorter LaMP run
scored 0.11 pooled against 0.41 max-over-queries (strict text-to-motion R@1, 290 test clips).

Older formats: format 1 stored the (N, Q, D) per-query embeddings for max-over-queries; format 2
referenced every source by absolute path. `Library.open` refuses both (LegacyLibraryError);
`open_library` upgrades them: format 1 with the bundle it was made with by pooling the stored
queries exactly as the model pools them (no source motion needed), with any other bundle by
re-embedding every source motion; absolute sources become relative ones (the library's own copies
to the library, the others to the folder they all lie in, which becomes the indexed root).

Every error reading a library (a missing or unreadable file, a folder where a file should be,
damaged JSON or arrays) is a LibraryError naming the file.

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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Callable, Iterable, Sequence

import numpy as np

from backend.files import atomic_save_npy, atomic_write_json, new_directory_mode, read_json
from backend.text_checks import encoding_problem

if TYPE_CHECKING:
    from backend.service.engine import Engine

FORMAT_VERSION = 3
LEGACY_FORMAT_VERSION = 1  # (N, Q, D) per-query embeddings, max-over-queries search
ABSOLUTE_SOURCES_FORMAT_VERSION = 2  # pooled embeddings, sources by absolute path, no root
MANIFEST = "manifest.json"
EMBEDDINGS = "embeddings.npy"
ITEMS = "items.jsonl"
LOCK = ".lock"
MOTIONS = "motions"  # copies of the motions added through the API
SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
SIMILARITY = "pooled_cosine"
GENERATION = re.compile(r"^gen-(\d{6})$")
EMBED_BATCH = 32
MAX_SCANNED_FILES = 200_000  # what indexing a folder looks through for .bvh files, at most
BASES = ("root", "library")  # what an item's source is relative to

# progress(done, total, stage) while indexing; stage is "reading", "captioning" or "embedding"
Progress = Callable[[int, int, str], None]


class LibraryError(ValueError):
    """A library is missing, damaged, or cannot be used with this bundle."""


class LibraryExistsError(LibraryError):
    """A library was to be created where one already is."""


class UnknownIdsError(LibraryError):
    """Ids to remove that the library does not hold."""


class LegacyLibraryError(LibraryError):
    """A library in an older layout (format 1 or 2): `open_library` upgrades it."""


@dataclass(frozen=True)
class Item:
    id: str
    # relative path (POSIX) of a .npy holding features (T, F) or joints (T, J, 3), or of a .bvh, inside
    # the indexed root ("root") or the library folder ("library"). Items not yet in a library (what
    # humanml3d_items and bvh_items return, what Library.add takes) hold absolute paths.
    source: str
    frames: int
    fps: float
    captions: list[str] = field(default_factory=list)
    tags: list[str] = field(default_factory=list)
    start: int = 0  # the item's frames [start, end) of its source, at `fps` (a piece of a long take)
    end: int | None = None
    base: str = "root"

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
    """Items for every clip of a HumanML3D-layout folder (new_joint_vecs/, texts/), or of one split
    (absolute sources: `build_from_humanml3d` stores them relative to the folder)."""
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


def load_item_motion(item: Item, path: str | os.PathLike | None = None) -> np.ndarray:
    """The motion of an item, read from `path` (default: its source as given, for items not yet in
    a library; `Library.load_motion` resolves a stored item's source first): its .npy as stored, or
    its BVH file's joints at the item's rate, cut to the item's frames. OSError or ValueError
    (BVHError) when the source cannot be read."""
    path = str(item.source if path is None else path)
    if path.lower().endswith(".bvh"):
        from backend.motion.bvh_read import read_bvh_joints

        motion = read_bvh_joints(path, item.fps)
    else:
        motion = np.load(path, allow_pickle=False)
    return motion[item.start : item.end] if (item.start or item.end is not None) else motion


def _safe_id(text: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.") or "take"
    return cleaned if cleaned[0].isalnum() else "m" + cleaned


def bvh_items(
    folder: str | os.PathLike, fps: float = 20.0, max_frames: int = 196, progress: Progress | None = None
) -> list[Item]:
    """Items for every BVH file under `folder` (searched recursively, in sorted order), with absolute
    sources; a take longer than `max_frames` becomes equal pieces with their frame ranges. A file no
    joint map fits is refused, naming it and the joints it lacks."""
    from backend.motion.bvh_read import BVHError, piece_ranges, read_bvh_joints

    folder = Path(folder).resolve()
    if not folder.is_dir():
        raise LibraryError(f"{folder}: not a folder")
    paths = []
    for scanned, path in enumerate(folder.rglob("*"), 1):
        if scanned > MAX_SCANNED_FILES:
            raise LibraryError(
                f"{folder}: holds more than {MAX_SCANNED_FILES:,} files and folders; choose the folder "
                "that holds the takes"
            )
        if path.suffix.lower() == ".bvh" and path.is_file():
            paths.append(path)
    paths.sort()
    if not paths:
        raise LibraryError(f"{folder}: no .bvh files found")
    items: list[Item] = []
    taken: set[str] = set()
    for number, path in enumerate(paths):
        if progress is not None:
            progress(number, len(paths), "reading")
        try:
            joints = read_bvh_joints(path, fps)
        except BVHError as error:
            raise LibraryError(str(error)) from None
        except (OSError, UnicodeDecodeError) as error:
            raise LibraryError(f"{path}: cannot be read ({error})") from None
        if len(joints) < 2:
            raise LibraryError(f"{path}: has {len(joints)} frame at {fps:g} fps; a motion needs at least 2")
        ranges = piece_ranges(len(joints), max_frames)
        stem = _safe_id(str(path.relative_to(folder).with_suffix("")))[:110]
        for index, (start, end) in enumerate(ranges):
            item_id = stem if len(ranges) == 1 else f"{stem}-p{index + 1}"
            base, suffix = item_id, 2
            while item_id in taken:
                item_id, suffix = f"{base}-{suffix}", suffix + 1
            taken.add(item_id)
            seconds = f"{start / fps:.2f}-{(end - 1) / fps:.2f}s"
            items.append(
                Item(
                    id=item_id,
                    source=str(path),
                    frames=end - start,
                    fps=fps,
                    tags=[f"file:{path.relative_to(folder)}", f"time:{seconds}"],
                    start=start,
                    end=end,
                )
            )
    if progress is not None:
        progress(len(paths), len(paths), "reading")
    return items


# -- where motions are ------------------------------------------------------------------------------
def _root_record(root: Path, library: Path) -> dict:
    """The manifest's record of an indexed root: its absolute path and its path from the library."""
    root = root.resolve()
    return {"path": str(root), "relative": os.path.relpath(root, library.resolve())}


def _relative_source(source: Path, base: Path, item_id: str) -> str:
    """An absolute source -> its POSIX path relative to `base`; LibraryError when outside it."""
    resolved, base = Path(source).resolve(), base.resolve()
    if not resolved.is_relative_to(base):
        raise LibraryError(f"item {item_id!r}: its motion {source} lies outside the library's root {base}")
    return resolved.relative_to(base).as_posix()


def _stored_items(items: Sequence[Item], root: Path | None) -> list[Item]:
    """Items with absolute sources -> items whose sources are relative to the indexed `root`."""
    if items and root is None:
        raise LibraryError("indexed motions need the library's root")
    return [replace(item, source=_relative_source(Path(item.source), root, item.id), base="root") for item in items]


def _check_source_text(item: Item, where: Path) -> None:
    """A stored source must be a relative path that stays inside its base (checked without touching
    the disk, when a library is opened; `Library.source_path` also follows symbolic links)."""
    source = PurePosixPath(item.source) if isinstance(item.source, str) else None
    if item.base not in BASES:
        raise LibraryError(f"{where}: item {item.id!r} has base {item.base!r}; expected one of {BASES}")
    if (
        source is None
        or not item.source
        or source.is_absolute()
        or ".." in source.parts
        or "\\" in item.source
        or ":" in item.source.split("/", 1)[0]
    ):
        raise LibraryError(
            f"{where}: item {item.id!r}: its source {item.source!r} points outside the library's "
            f"{'folder' if item.base == 'library' else 'root'}; sources are paths inside it"
        )


# -- embedding --------------------------------------------------------------------------------------
def _refuse_known_ids(library: "Library", ids: Sequence[str]) -> None:
    clash = sorted(set(ids) & set(library.ids))
    if clash:
        raise LibraryError(f"ids already in the library: {clash[:5]}")


def pool_queries(queries: np.ndarray) -> np.ndarray:
    """(N, Q, D) normalised per-query embeddings -> (N, D) float32 pooled embeddings: the normalised
    mean over queries, as LampModel.motion_features pools them."""
    mean = np.asarray(queries, dtype=np.float32).mean(axis=1)
    return (mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _embed_arrays(engine: Engine, motions: Sequence[np.ndarray]) -> np.ndarray:
    """(N, D) float32 pooled embeddings of motions (joints or features), in batches."""
    parts = [
        engine.embed_motion(list(motions[start : start + EMBED_BATCH]), pooled=True)
        for start in range(0, len(motions), EMBED_BATCH)
    ]
    if not parts:
        return np.zeros((0, engine.bundle.manifest["dims"]["embedding"]), dtype=np.float32)
    return np.concatenate(parts).astype(np.float32)


def _read_motion(item: Item, locate: Callable[[Item], Path] | None) -> np.ndarray:
    path = Path(item.source) if locate is None else locate(item)
    try:
        return load_item_motion(item, path)
    except (OSError, ValueError) as error:
        raise LibraryError(f"item {item.id!r}: cannot read its motion {path} ({error})") from None


def _embed_items(
    engine: Engine,
    items: Sequence[Item],
    locate: Callable[[Item], Path] | None = None,
    progress: Progress | None = None,
) -> np.ndarray:
    """(N, D) float32 pooled embeddings of the items' motions, read a batch at a time from where
    `locate(item)` says (default: the item's own, absolute, source)."""
    parts = []
    for start in range(0, len(items), EMBED_BATCH):
        batch = items[start : start + EMBED_BATCH]
        parts.append(_embed_arrays(engine, [_read_motion(item, locate) for item in batch]))
        if progress is not None:
            progress(start + len(batch), len(items), "embedding")
    return np.concatenate(parts) if parts else _embed_arrays(engine, [])


# -- writing ----------------------------------------------------------------------------------------
def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def _writer_lock(path: Path, create: bool = False):
    """The library's writer lock. Only a writer that makes a new library creates the folder: one
    that changes a library deleted meanwhile fails instead of bringing an empty one back."""
    if create:
        path.mkdir(parents=True, exist_ok=True)
    try:
        handle = open(path / LOCK, "a")
    except FileNotFoundError:
        raise LibraryError(f"{path} is not a motion library (it was removed)") from None
    except OSError as error:
        raise LibraryError(f"{path / LOCK}: cannot be opened ({error.strerror or error})") from None
    with handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _generations(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir() if p.is_dir() and GENERATION.match(p.name))


def _commit(
    path: Path, bundle_hash: str, skeleton: str, embeddings: np.ndarray, items: Sequence[Item], root: dict | None
) -> None:
    """Write a complete new generation, point manifest.json at it, then drop the older ones. Items
    must hold stored (relative) sources."""
    if embeddings.ndim != 2 or embeddings.shape[0] != len(items):
        raise LibraryError(f"embeddings {embeddings.shape} do not match {len(items)} items")
    ids = [item.id for item in items]
    if len(set(ids)) != len(ids):
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        raise LibraryError(f"duplicate item ids: {duplicates[:5]}")
    for item in items:
        _check_source_text(item, path)
        if item.base == "root" and root is None:
            raise LibraryError(f"item {item.id!r} refers to the indexed root, and the library has none")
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
    atomic_write_json(
        path / MANIFEST,
        {
            "format_version": FORMAT_VERSION,
            "bundle_hash": bundle_hash,
            "skeleton": skeleton,
            "similarity": SIMILARITY,
            "count": len(items),
            "generation": name,
            "dims": {"embedding": int(embeddings.shape[1])},
            "root": root,
        },
    )
    # Older generations and leftovers of crashed writers are no longer referenced. The previous
    # generation stays one commit longer: a reader that read the manifest just before this commit
    # is still opening it (writers hold the lock; readers do not).
    keep = {name, *existing[-1:]}
    for entry in path.iterdir():
        if (
            entry.name not in keep
            and entry.is_dir()
            and (GENERATION.match(entry.name) or entry.name.endswith(".partial"))
        ):
            shutil.rmtree(entry, ignore_errors=True)


# -- reading ----------------------------------------------------------------------------------------
def _read_generation(
    path: Path, expected_version: int | tuple[int, ...], attempts: int = 5
) -> tuple[dict, np.ndarray, list[Item]]:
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


def _unreadable(file: Path, error: BaseException) -> LibraryError:
    reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)
    return LibraryError(f"{file}: cannot be read ({type(error).__name__}: {reason})")


def _read_manifest(path: Path) -> dict:
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise LibraryError(f"{path} is not a motion library (no {MANIFEST})")
    try:
        manifest = read_json(manifest_path, LibraryError)
    except (OSError, RecursionError) as error:
        raise _unreadable(manifest_path, error) from None
    if not isinstance(manifest, dict):
        raise LibraryError(f"{manifest_path}: expected a JSON object; got {type(manifest).__name__}")
    return manifest


def _check_manifest(manifest: dict, manifest_path: Path) -> None:
    """The fields a reader relies on, of the right types (a damaged manifest is a clear error)."""
    expected = {"bundle_hash": str, "skeleton": str, "count": int, "dims": dict}
    for key, kind in expected.items():
        if not isinstance(manifest.get(key), kind) or isinstance(manifest.get(key), bool):
            raise LibraryError(f"{manifest_path}: field {key!r} must be a {kind.__name__}; got {manifest.get(key)!r}")
    if not isinstance(manifest["dims"].get("embedding", 0), int):
        raise LibraryError(f"{manifest_path}: dims.embedding must be an integer")
    root = manifest.get("root")
    if root is not None and not (
        isinstance(root, dict) and isinstance(root.get("path"), str) and isinstance(root.get("relative", ""), str)
    ):
        raise LibraryError(f"{manifest_path}: root must be null or {{path, relative}}; got {root!r}")


def _generation_folder(path: Path, manifest: dict) -> Path:
    """The generation the manifest names: a gen-NNNNNN folder of the library itself, never a path
    that leads elsewhere (../other/gen-000004, a symbolic link out of the library)."""
    name = manifest.get("generation")
    if not isinstance(name, str) or not GENERATION.match(name):
        raise LibraryError(
            f"{path / MANIFEST}: generation {name!r} is not a folder of the library (expected gen-NNNNNN)"
        )
    folder = path / name
    try:
        inside = folder.resolve().parent == path.resolve()
    except OSError as error:
        raise _unreadable(folder, error) from None
    if not inside:
        raise LibraryError(f"{path / MANIFEST}: generation {name} leads outside the library ({folder.resolve()})")
    return folder


def _read_items(file: Path) -> list[Item]:
    try:
        lines = file.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise
    except UnicodeDecodeError as error:
        raise LibraryError(f"{file}: damaged library data (not UTF-8: {error})") from None
    except OSError as error:
        raise _unreadable(file, error) from None
    items = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            fields = json.loads(line)
            if not isinstance(fields, dict):
                raise TypeError(f"expected an object; got {type(fields).__name__}")
            item = Item(**fields)
        except (ValueError, TypeError, RecursionError) as error:
            raise LibraryError(f"{file}: damaged library data at line {number} ({error})") from None
        if not isinstance(item.id, str) or not isinstance(item.captions, list) or not isinstance(item.tags, list):
            raise LibraryError(f"{file}: damaged library data at line {number} (id, captions or tags)")
        items.append(item)
    return items


def _read_generation_once(path: Path, expected_version: int | tuple[int, ...]) -> tuple[dict, np.ndarray, list[Item]]:
    manifest_path = path / MANIFEST
    manifest = _read_manifest(path)
    version = manifest.get("format_version")
    accepted = expected_version if isinstance(expected_version, tuple) else (expected_version,)
    if version not in accepted:
        if version in (LEGACY_FORMAT_VERSION, ABSOLUTE_SOURCES_FORMAT_VERSION):
            what = "per-query embeddings" if version == LEGACY_FORMAT_VERSION else "sources by absolute path"
            raise LegacyLibraryError(
                f"{manifest_path}: format_version {version} ({what}); open it with "
                "open_library() (the service and the command line do) to upgrade it"
            )
        raise LibraryError(f"{manifest_path}: unknown format_version {version!r}")
    _check_manifest(manifest, manifest_path)
    data = _generation_folder(path, manifest)
    embeddings_file, items_file = data / EMBEDDINGS, data / ITEMS
    try:
        try:
            embeddings = np.load(embeddings_file, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise
        except OSError as error:
            raise _unreadable(embeddings_file, error) from None
        except (ValueError, TypeError, EOFError) as error:
            raise LibraryError(f"{embeddings_file}: damaged library data ({error})") from None
        items = _read_items(items_file)
    except FileNotFoundError as error:
        message = f"{path}: generation {manifest.get('generation')} is incomplete ({error.filename})"
        try:
            moved_on = _read_manifest(path).get("generation") != manifest.get("generation")
        except LibraryError:
            moved_on = False
        if moved_on:
            raise _GenerationGone(message) from None
        raise LibraryError(message) from None
    if (
        not isinstance(embeddings, np.ndarray)
        or embeddings.shape[:1] != (len(items),)
        or len(items) != manifest.get("count")
    ):
        raise LibraryError(
            f"{data}: {getattr(embeddings, 'shape', '?')} embeddings for {len(items)} items "
            f"(manifest count {manifest.get('count')})"
        )
    if version == FORMAT_VERSION:
        for item in items:
            _check_source_text(item, items_file)
            if item.base == "root" and manifest.get("root") is None:
                raise LibraryError(f"{items_file}: item {item.id!r} refers to the indexed root; the manifest has none")
    return manifest, embeddings, items


class Library:
    """One generation of a library, loaded (embeddings memory-mapped: the map, and the file it keeps
    open, go with the last reference to the Library)."""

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
            raise LibraryError(
                f"{path / str(manifest.get('generation'))}: embeddings {embeddings.shape}, expected "
                f"(N, {manifest.get('dims', {}).get('embedding')})"
            )
        return cls(path, manifest, embeddings, items)

    @property
    def bundle_hash(self) -> str:
        return self.manifest["bundle_hash"]

    def __len__(self) -> int:
        return len(self.items)

    @property
    def ids(self) -> list[str]:
        return [item.id for item in self.items]

    def item(self, item_id: str) -> Item | None:
        return next((item for item in self.items if item.id == item_id), None)

    # -- where its motions are ------------------------------------------------------------------
    @property
    def root_record(self) -> dict | None:
        return self.manifest.get("root")

    def root(self) -> Path | None:
        """The indexed root as it is found now: relative to the library first (a library moved or
        copied together with its root), else at its absolute path (a library moved alone); None
        for a library without one. LibraryError naming both places when it is in neither."""
        record = self.root_record
        if record is None:
            return None
        candidates = [self.path / record["relative"]] if record.get("relative") else []
        candidates.append(Path(record["path"]))
        for candidate in candidates:
            if candidate.is_dir():
                return candidate.resolve()
        beside = f" (nor at {record['relative']} from the library)" if record.get("relative") else ""
        raise LibraryError(
            f"library {self.path.name!r}: its indexed root {record['path']} is missing{beside}; "
            "move the folder back, or index it again"
        )

    def base_folder(self, item: Item) -> Path:
        return self.path.resolve() if item.base == "library" else self.root()

    def source_path(self, item: Item) -> Path:
        """Where the item's motion is, resolved (symbolic links followed); LibraryError when that
        is outside the item's base (the library folder or the indexed root) or the root is missing."""
        _check_source_text(item, self.path)
        base = self.base_folder(item)
        path = (base / item.source).resolve()
        if not path.is_relative_to(base):
            raise LibraryError(
                f"library {self.path.name!r}: the motion of {item.id!r} ({item.source}) resolves to "
                f"{path}, outside the library's {'folder' if item.base == 'library' else 'root'} {base}"
            )
        return path

    def load_motion(self, item: Item) -> np.ndarray:
        """The item's motion (load_item_motion from its resolved source); LibraryError naming the
        file when it is missing, damaged or outside its base."""
        return _read_motion(item, self.source_path)

    # -- searching ----------------------------------------------------------------------------
    def scores(self, query: np.ndarray) -> np.ndarray:
        """(D,) normalised query embedding -> (N,) float32 cosine with every item's pooled embedding."""
        query = np.asarray(query, dtype=np.float32)
        if query.shape != (self.embeddings.shape[1],):
            raise ValueError(f"query embedding must have shape ({self.embeddings.shape[1]},); got {query.shape}")
        if len(self.embeddings) == 0:
            return np.zeros(0, dtype=np.float32)
        try:
            return self.embeddings @ query
        except (OSError, ValueError) as error:  # e.g. the mapped file was truncated under us
            raise LibraryError(
                f"{self.path / str(self.manifest.get('generation')) / EMBEDDINGS}: cannot be read ({error})"
            ) from None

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
        return [
            Hit(
                id=self.items[int(r)].id,
                score=float(scores[r]),
                caption=self.items[int(r)].captions[0] if self.items[int(r)].captions else "",
                captions=list(self.items[int(r)].captions),
                source=self.items[int(r)].source,
            )
            for r in rows
        ]

    def search_text(self, engine: Engine, text: str, k: int = 5) -> list[Hit]:
        self._check_bundle(engine)
        return self.best(engine.embed_text([text])[0], k)

    def search_motion(self, engine: Engine, motion: np.ndarray, k: int = 5) -> list[Hit]:
        """Joints (T, J, 3) or features (T, F) -> the k most similar items."""
        self._check_bundle(engine)
        return self.best(engine.embed_motion([motion], pooled=True)[0], k)

    def _check_bundle(self, engine: Engine) -> None:
        if engine.bundle.hash != self.bundle_hash:
            raise LibraryError(f"{self.path} was embedded with another bundle; open it with open_library() to re-embed")

    def _commit(
        self, current: "Library", embeddings: np.ndarray, items: Sequence[Item], root: dict | None = None
    ) -> None:
        _commit(
            self.path,
            current.bundle_hash,
            current.manifest["skeleton"],
            embeddings,
            items,
            current.root_record if root is None else root,
        )

    # -- changing (each returns the new, committed library) -------------------------------------
    def add(self, engine: Engine, items: Sequence[Item]) -> "Library":
        """Add items whose motions are files anywhere (absolute sources): each is copied into the
        library (motions/<id>.npy, the item's frames only), as the motions added through the service are."""
        motions = []
        for item in items:
            motion = _read_motion(item, None).astype(np.float32)
            motions.append((item.id, motion, list(item.captions), list(item.tags)))
        return self.add_motions(engine, motions, fps=items[0].fps if items else None)

    def add_motions(
        self, engine: Engine, motions: Sequence[tuple[str, np.ndarray, list[str], list[str]]], fps: float | None = None
    ) -> "Library":
        """Add (id, joints or features, captions, tags) motions that have no file of their own (e.g.
        posted by Blender): each is kept as motions/<id>.npy inside the library, for re-embedding.

        Ids are checked (safe names, unique, not yet in the library) before any file is written, and
        again under the writer lock, so a refused id never touches the motion file of the item that
        already holds it. A motion whose id the library holds with the same motion, captions and tags
        (a retried request whose first attempt was committed but not answered) is accepted as it is."""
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
                    problem = (
                        encoding_problem(text)
                        if isinstance(text, str)
                        else f"must be a string; got {type(text).__name__}"
                    )
                    if problem is not None:
                        raise LibraryError(f"id {item_id!r}: a {kind} {problem}")
        arrays = [np.asarray(motion, dtype=np.float32) for _, motion, _, _ in motions]
        fresh = self._new_motions(Library.open(self.path), motions, arrays)
        if not fresh:
            return Library.open(self.path)
        embeddings = _embed_arrays(engine, [arrays[i] for i in fresh])  # slow: outside the lock
        items = [
            Item(
                id=motions[i][0],
                source=f"{MOTIONS}/{motions[i][0]}.npy",
                frames=int(arrays[i].shape[0]),
                fps=float(fps or engine.bundle.fps),
                captions=list(motions[i][2]),
                tags=list(motions[i][3]),
                base="library",
            )
            for i in fresh
        ]
        with _writer_lock(self.path):
            current = Library.open(self.path)  # another writer may have committed meanwhile
            current._check_bundle(engine)
            if self._new_motions(current, motions, arrays) != fresh:
                raise LibraryError(f"ids already in the library: {sorted(set(ids) & set(current.ids))[:5]}")
            (self.path / MOTIONS).mkdir(exist_ok=True)
            written = []
            try:
                for item, i in zip(items, fresh):
                    written.append(atomic_save_npy(self.path / item.source, arrays[i]))
                self._commit(
                    current, np.concatenate([np.asarray(current.embeddings), embeddings]), current.items + items
                )
            except BaseException:
                for file in written:  # new ids only (checked above): nothing else refers to them
                    file.unlink(missing_ok=True)
                raise
        return Library.open(self.path)

    def _new_motions(
        self,
        current: "Library",
        motions: Sequence[tuple[str, np.ndarray, list[str], list[str]]],
        arrays: Sequence[np.ndarray],
    ) -> list[int]:
        """Indices of the motions to add; LibraryError for an id the library holds with anything else
        than exactly this motion, captions and tags."""
        held = {item.id: item for item in current.items}
        fresh, clash = [], []
        for i, (item_id, _, captions, tags) in enumerate(motions):
            item = held.get(item_id)
            if item is None:
                fresh.append(i)
            elif not current._holds(item, arrays[i], captions, tags):
                clash.append(item_id)
        if clash:
            raise LibraryError(f"ids already in the library: {sorted(clash)[:5]}")
        return fresh

    def _holds(self, item: Item, array: np.ndarray, captions: Sequence[str], tags: Sequence[str]) -> bool:
        if item.base != "library" or list(item.captions) != list(captions) or list(item.tags) != list(tags):
            return False
        try:
            stored = np.load(self.source_path(item), allow_pickle=False)
        except (OSError, ValueError, LibraryError):
            return False
        return stored.shape == array.shape and np.array_equal(stored, array)

    def add_indexed(
        self, engine: Engine, items: Sequence[Item], root: Path | None = None, progress: Progress | None = None
    ) -> "Library":
        """Add items of indexed files (absolute sources inside the library's root, referenced in place;
        `root` becomes the root of a library that has none yet). Items of the same file and frames as
        one the library holds are skipped; an id taken by another item gets a numeric suffix."""
        self._check_bundle(engine)
        current = Library.open(self.path)
        record = current.root_record or (None if root is None else _root_record(Path(root), self.path))
        if record is None:
            raise LibraryError(f"library {self.path.name!r} has no indexed root: index a folder into it first")
        base = Library(self.path, {**current.manifest, "root": record}, current.embeddings, current.items).root()
        stored = _stored_items(items, base)
        known = {(i.source, i.start, i.end) for i in current.items if i.base == "root"}
        taken = set(current.ids)
        new = []
        for item in stored:
            if (item.source, item.start, item.end) in known:
                continue
            item_id, suffix = item.id, 2
            while item_id in taken:
                item_id, suffix = f"{item.id}-{suffix}", suffix + 1
            taken.add(item_id)
            new.append(replace(item, id=item_id))
        if not new:
            return current
        embeddings = _embed_items(engine, new, lambda i: base / i.source, progress=progress)
        with _writer_lock(self.path):
            latest = Library.open(self.path)
            latest._check_bundle(engine)
            if latest.root_record not in (None, record) or set(latest.ids) & {i.id for i in new}:
                raise LibraryError(f"library {self.path.name!r} changed while the folder was indexed; index it again")
            self._commit(
                latest, np.concatenate([np.asarray(latest.embeddings), embeddings]), latest.items + new, root=record
            )
        return Library.open(self.path)

    def remove(self, ids: Iterable[str]) -> "Library":
        wanted = set(ids)
        with _writer_lock(self.path):
            current = Library.open(self.path)
            unknown = sorted(wanted - set(current.ids))
            if unknown:
                raise UnknownIdsError(f"ids not in the library: {unknown[:5]}")
            keep = [i for i, item in enumerate(current.items) if item.id not in wanted]
            self._commit(current, np.asarray(current.embeddings)[keep], [current.items[i] for i in keep])
            # the library's own copies go once the commit no longer references them
            for item in current.items:
                if item.id in wanted and item.base == "library":
                    try:
                        current.source_path(item).unlink(missing_ok=True)
                    except (LibraryError, OSError):
                        pass
        return Library.open(self.path)

    def reembed(self, engine: Engine) -> "Library":
        """Embed every item again with `engine`'s bundle (its sources must still exist)."""
        missing = []
        for item in self.items:
            try:
                if not self.source_path(item).is_file():
                    missing.append(item.source)
            except LibraryError as error:
                missing.append(str(error))
        if missing:
            raise LibraryError(
                f"{self.path} was made with bundle {self.bundle_hash[:12]} and cannot be re-embedded with "
                f"{engine.bundle.hash[:12]}: {len(missing)} source motion(s) are gone, e.g. {missing[0]}; "
                "rebuild it with `python -m backend index`"
            )
        embeddings = _embed_items(engine, self.items, self.source_path)
        with _writer_lock(self.path):
            _commit(self.path, engine.bundle.hash, engine.bundle.skeleton, embeddings, self.items, self.root_record)
        return Library.open(self.path)


def create_library(
    path: str | os.PathLike,
    engine: Engine,
    items: Sequence[Item],
    root: str | os.PathLike | None = None,
    progress: Progress | None = None,
) -> Library:
    """A new library at `path` (refused if one is there) holding `items` (absolute sources inside
    the indexed `root`, referenced in place)."""
    path = Path(path)
    refusal = f"{path} already holds a library; add to it or remove it first"
    if (path / MANIFEST).exists():
        raise LibraryExistsError(refusal)
    embeddings = _embed_items(engine, items, progress=progress)
    with _writer_lock(path, create=True):
        if (path / MANIFEST).exists():  # another writer created it while we embedded
            raise LibraryExistsError(refusal)
        record = None if root is None else _root_record(Path(root), path)
        _commit(
            path,
            engine.bundle.hash,
            engine.bundle.skeleton,
            embeddings,
            _stored_items(items, None if root is None else Path(root)),
            record,
        )
    return Library.open(path)


def _replace_library(
    path: Path, engine: Engine, items: Sequence[Item], root: Path, progress: Progress | None = None
) -> Library:
    """Swap an existing library's content for `items` (absolute sources inside `root`) atomically."""
    embeddings = _embed_items(engine, items, progress=progress)
    with _writer_lock(path):
        _commit(
            path,
            engine.bundle.hash,
            engine.bundle.skeleton,
            embeddings,
            _stored_items(items, root),
            _root_record(root, path),
        )
    return Library.open(path)


def build_from_humanml3d(
    data_dir: str | os.PathLike,
    path: str | os.PathLike,
    engine: Engine,
    split: str | None = None,
    replace: bool = False,
) -> Library:
    """Index a HumanML3D-layout folder (it becomes the library's root); `replace` swaps an existing
    library's content atomically."""
    items = humanml3d_items(data_dir, split, fps=engine.bundle.fps)
    path, root = Path(path), Path(data_dir).resolve()
    if (path / MANIFEST).exists():
        if not replace:
            raise LibraryError(f"{path} already holds a library; pass --replace to rebuild it")
        return _replace_library(path, engine, items, root)
    return create_library(path, engine, items, root=root)


class IndexingCancelled(Exception):
    """Raised by a progress callback to stop indexing; nothing is written."""


def caption_items(
    engine: Engine, items: Sequence[Item], beams: int | None = None, progress: Progress | None = None
) -> list[Item]:
    """The items with the bundle's caption of each (read from their absolute sources), in batches;
    the items as they are when the bundle has no captioner."""
    if not engine.bundle.has_stage("m2t"):
        return list(items)
    captioned: list[Item] = []
    for start in range(0, len(items), EMBED_BATCH):
        batch = items[start : start + EMBED_BATCH]
        captions = engine.caption([_read_motion(item, None) for item in batch], beams=beams)
        captioned += [replace(item, captions=[caption]) for item, caption in zip(batch, captions)]
        if progress is not None:
            progress(len(captioned), len(items), "captioning")
    return captioned


def index_bvh_folder(
    folder: str | os.PathLike,
    path: str | os.PathLike,
    engine: Engine,
    mode: str = "create",
    beams: int | None = None,
    progress: Progress | None = None,
) -> Library:
    """Index a folder of BVH files into the library at `path`: each take (or piece) captioned by
    the bundle's captioner (when it has one) and embedded by LaMP, referenced in place. `mode`:
    "create" (a new library; `folder` becomes its root), "replace" (the library's content becomes
    the folder's, the folder its root) or "add" (into an existing library: `folder` must be its root
    or inside it, or becomes the root of a library that has none; takes it already holds are
    skipped). `progress(done, total, stage)` may raise IndexingCancelled: nothing is written."""
    if mode not in ("create", "replace", "add"):
        raise ValueError(f"mode must be create, replace or add; got {mode!r}")
    folder, path = Path(folder).resolve(), Path(path)
    exists = (path / MANIFEST).exists()
    if mode == "create" and exists:
        raise LibraryExistsError(f"{path} already holds a library; pass --replace to rebuild it")
    library = Library.open(path) if mode == "add" else None
    if library is not None:
        library._check_bundle(engine)
        if library.root_record is not None and not folder.is_relative_to(library.root()):
            raise LibraryError(
                f"{folder} is outside library {path.name!r}'s indexed root {library.root()}: a "
                "library indexes one folder (and what it holds); index this one into a new library"
            )
    items = bvh_items(folder, fps=engine.bundle.fps, max_frames=engine.max_frames, progress=progress)
    if library is not None:  # what the library already holds is neither captioned nor embedded again
        root = library.root() or folder
        known = {(i.source, i.start, i.end) for i in library.items if i.base == "root"}
        items = [i for i in items if (_relative_source(Path(i.source), root, i.id), i.start, i.end) not in known]
    captioned = caption_items(engine, items, beams=beams, progress=progress)
    if library is not None:
        return library.add_indexed(engine, captioned, root=folder, progress=progress)
    if mode == "replace" and exists:
        return _replace_library(path, engine, captioned, folder, progress=progress)
    return create_library(path, engine, captioned, root=folder, progress=progress)


def build_from_bvh_folder(
    folder: str | os.PathLike,
    path: str | os.PathLike,
    engine: Engine,
    replace: bool = False,
    beams: int | None = None,
    progress: Progress | None = None,
) -> Library:
    """Index a folder of BVH files into a new library (or, with `replace`, rebuild one): each take
    (or piece) captioned by the bundle's captioner (when it has one) and embedded by LaMP, so it is
    searchable by text and by example motion; the folder becomes the library's root."""
    return index_bvh_folder(
        folder, path, engine, mode="replace" if replace else "create", beams=beams, progress=progress
    )


def delete_library(path: str | os.PathLike) -> None:
    """Remove a library folder (its own copies of motions with it; indexed files stay where they are),
    after any writer in progress: it is renamed away first, so no reader sees half of it."""
    path = Path(path)
    if not (path / MANIFEST).is_file():
        raise LibraryError(f"{path} is not a motion library (no {MANIFEST})")
    with _writer_lock(path):
        trash = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".deleted"))
        os.replace(path, trash / path.name)
    shutil.rmtree(trash, ignore_errors=True)


# -- upgrading --------------------------------------------------------------------------------------
def _upgraded_items(path: Path, items: Sequence[Item]) -> tuple[list[Item], dict | None]:
    """Items of format 1 or 2 (absolute sources) -> relative ones and the root record: the library's
    own copies (under motions/) relative to it, every other source relative to the folder they all
    lie in, which becomes the indexed root."""
    own = (path / MOTIONS).resolve()
    outside = [Path(i.source).resolve() for i in items if not Path(i.source).resolve().is_relative_to(own)]
    root = Path(os.path.commonpath([str(p.parent) for p in outside])) if outside else None
    upgraded = []
    for item in items:
        source = Path(item.source).resolve()
        if source.is_relative_to(own):
            upgraded.append(replace(item, source=source.relative_to(path.resolve()).as_posix(), base="library"))
        else:
            upgraded.append(replace(item, source=source.relative_to(root).as_posix(), base="root"))
    return upgraded, (None if root is None else _root_record(root, path))


def upgrade_legacy_library(path: str | os.PathLike, engine: Engine) -> Library:
    """Rewrite a format 1 library (per-query embeddings) or a format 2 one (absolute sources) as the
    current format, for `engine`."""
    path = Path(path)
    with _writer_lock(path):
        try:
            return Library.open(path)  # another process upgraded it meanwhile
        except LegacyLibraryError:
            pass
        manifest, stored, items = _read_generation(path, (LEGACY_FORMAT_VERSION, ABSOLUTE_SOURCES_FORMAT_VERSION))
        items, root = _upgraded_items(path, items)
        if manifest.get("format_version") == ABSOLUTE_SOURCES_FORMAT_VERSION:
            if stored.ndim != 2:
                raise LibraryError(
                    f"{path / str(manifest.get('generation'))}: format 2 embeddings must be (N, D); got {stored.shape}"
                )
            _commit(path, manifest["bundle_hash"], manifest["skeleton"], np.asarray(stored), items, root)
            library = Library.open(path)
            return library if library.bundle_hash == engine.bundle.hash else library.reembed(engine)
        if stored.ndim != 3:
            raise LibraryError(
                f"{path / str(manifest.get('generation'))}: format 1 embeddings must be (N, Q, D); got {stored.shape}"
            )
        if manifest.get("bundle_hash") == engine.bundle.hash:
            # the pooled embedding is a function of the stored queries: exact, and needs no source
            _commit(path, engine.bundle.hash, engine.bundle.skeleton, pool_queries(stored), items, root)
            return Library.open(path)
    # made with another bundle: embed again (outside the lock, as any re-embedding)
    legacy = Library(
        path,
        {**manifest, "bundle_hash": manifest.get("bundle_hash", ""), "root": root},
        np.zeros((len(items), 0), dtype=np.float32),
        items,
    )
    return legacy.reembed(engine)


def open_library(path: str | os.PathLike, engine: Engine) -> Library:
    """Open a library for `engine`'s bundle: a library of an older format is upgraded, and one made
    with another bundle is re-embedded first."""
    try:
        library = Library.open(path)
    except LegacyLibraryError:
        library = upgrade_legacy_library(path, engine)
    if library.bundle_hash != engine.bundle.hash:
        library = library.reembed(engine)
    return library
