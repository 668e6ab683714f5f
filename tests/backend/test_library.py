"""Motion libraries: build, search (exact pooled Stage 2 similarity), add/remove, re-embedding on a
new bundle, upgrading format 1 libraries, and crash safety of updates."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from backend.library import (
    Item,
    LegacyLibraryError,
    Library,
    LibraryError,
    build_from_humanml3d,
    create_library,
    humanml3d_items,
    open_library,
)
from backend.service.engine import Engine
from tests.backend.bundle_helpers import make_tiny_bundle, write_tiny_humanml3d

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("lib")
    bundle = make_tiny_bundle(root, seed=0)
    data = write_tiny_humanml3d(root / "data", count=8)
    return root, bundle, data, Engine(bundle)


def _fresh(world, tmp_path, name="library"):
    _, _, data, engine = world
    return build_from_humanml3d(data, tmp_path / name, engine)


def test_build_layout(world, tmp_path):
    library = _fresh(world, tmp_path)
    manifest = json.loads((tmp_path / "library" / "manifest.json").read_text())
    assert manifest["bundle_hash"] == world[3].bundle.hash and manifest["count"] == 8
    data = tmp_path / "library" / manifest["generation"]
    embeddings = np.load(data / "embeddings.npy")
    assert embeddings.shape == (8, 16) and embeddings.dtype == np.float32
    assert manifest["format_version"] == 3 and manifest["similarity"] == "pooled_cosine"
    assert manifest["root"] == {
        "path": str(world[2].resolve()),
        "relative": os.path.relpath(world[2].resolve(), (tmp_path / "library").resolve()),
    }
    np.testing.assert_allclose(np.linalg.norm(embeddings, axis=-1), 1, atol=1e-5)
    items = [json.loads(line) for line in (data / "items.jsonl").read_text().splitlines()]
    assert items[0]["id"] == "000000" and items[0]["captions"] == ["a person walks number 0", "someone moves 0"]
    assert items[0]["frames"] == np.load(world[2] / "new_joint_vecs" / "000000.npy").shape[0]
    assert items[0]["fps"] == 20.0
    assert items[0]["source"] == "new_joint_vecs/000000.npy" and items[0]["base"] == "root"  # relative to the root
    assert len(library) == 8


def test_split_only(world, tmp_path):
    items = humanml3d_items(world[2], split="test")
    assert [i.id for i in items] == ["000000", "000001", "000002", "000003"]


def test_text_scores_equal_stage2_pooled_similarity(world, tmp_path):
    _, _, data, engine = world
    library = _fresh(world, tmp_path)
    hits = library.search_text(engine, "a person walks forward", k=8)
    assert len(hits) == 8
    # the reference: Stage 2's pooled similarity (cosine with the normalised mean of the normalised
    # query embeddings), computed in torch from freshly embedded motions, one at a time
    text = torch.from_numpy(engine.embed_text(["a person walks forward"]))
    motions = [np.load(data / "new_joint_vecs" / f"{h.id}.npy") for h in hits]
    queries = torch.from_numpy(np.concatenate([engine.embed_motion([m]) for m in motions]))
    expected = (text @ torch.nn.functional.normalize(queries.mean(dim=1), dim=-1).T)[0].numpy()
    np.testing.assert_allclose([h.score for h in hits], expected, atol=1e-5)
    assert [h.score for h in hits] == sorted((h.score for h in hits), reverse=True)
    assert hits[0].caption == hits[0].captions[0]


def test_top_k_and_motion_search(world, tmp_path):
    _, _, data, engine = world
    library = _fresh(world, tmp_path)
    assert len(library.search_text(engine, "a person walks", k=3)) == 3
    example = np.load(data / "new_joint_vecs" / "000005.npy")
    hits = library.search_motion(engine, example, k=2)
    assert hits[0].id == "000005" and hits[0].score == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="k must be"):
        library.search_text(engine, "a person walks", k=0)


def test_add_and_remove(world, tmp_path):
    _, _, data, engine = world
    library = _fresh(world, tmp_path)
    source = tmp_path / "extra.npy"
    np.save(source, np.load(data / "new_joint_vecs" / "000003.npy"))
    library = library.add(
        engine, [Item(id="extra", source=str(source), frames=10, fps=20.0, captions=["extra clip"], tags=["mine"])]
    )
    assert len(library) == 9 and library.items[-1].tags == ["mine"]
    hits = library.search_motion(engine, np.load(source), k=2)
    assert {h.id for h in hits} == {"extra", "000003"}
    with pytest.raises(LibraryError, match="already in the library"):
        library.add(engine, [Item(id="extra", source=str(source), frames=10, fps=20.0)])
    library = library.remove(["extra", "000000"])
    assert len(library) == 7 and "extra" not in library.ids and "000000" not in library.ids
    reopened = Library.open(tmp_path / "library")
    assert reopened.ids == library.ids
    generations = sorted(p.name for p in (tmp_path / "library").iterdir() if p.name.startswith("gen-"))
    assert generations == ["gen-000002", "gen-000003"]  # the current one, and the previous for readers mid-open
    assert reopened.manifest["generation"] == "gen-000003"
    with pytest.raises(LibraryError, match="not in the library"):
        library.remove(["nope"])


def test_other_bundle_is_reembedded(world, tmp_path):
    root, _, data, engine = world
    library = _fresh(world, tmp_path)
    other = Engine(make_tiny_bundle(tmp_path / "other", seed=3))
    assert other.bundle.hash != engine.bundle.hash
    with pytest.raises(LibraryError, match="another bundle"):
        library.search_text(other, "a person walks")
    again = open_library(tmp_path / "library", other)
    assert again.bundle_hash == other.bundle.hash and again.ids == library.ids
    expected = other.embed_motion([np.load(data / "new_joint_vecs" / "000002.npy")], pooled=True)[0]
    np.testing.assert_allclose(again.embeddings[2], expected, atol=1e-5)


def test_other_bundle_with_sources_gone_is_refused(world, tmp_path):
    _, _, data, engine = world
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    build_from_humanml3d(copy, tmp_path / "library", engine)
    shutil.rmtree(copy / "new_joint_vecs")
    other = Engine(make_tiny_bundle(tmp_path / "other", seed=4))
    with pytest.raises(LibraryError, match="source motion.s. are gone"):
        open_library(tmp_path / "library", other)
    assert Library.open(tmp_path / "library").bundle_hash == engine.bundle.hash  # untouched


def test_existing_library_needs_replace(world, tmp_path):
    _fresh(world, tmp_path)
    with pytest.raises(LibraryError, match="--replace"):
        _fresh(world, tmp_path)
    assert len(build_from_humanml3d(world[2], tmp_path / "library", world[3], split="test", replace=True)) == 4


def test_not_a_library(tmp_path):
    with pytest.raises(LibraryError, match="not a motion library"):
        Library.open(tmp_path)


CRASH_SCRIPT = """
import sys, time, numpy as np
import backend.library as library_module
from backend.service.engine import Engine
from backend.library import Library, Item
engine = Engine(sys.argv[1])
library = Library.open(sys.argv[2])
real_save = np.save
def slow_save(handle, array):          # write half of the file, then wait to be killed
    real_save(handle, array)
    handle.truncate(handle.tell() // 2)
    handle.flush()
    print("writing", flush=True)
    time.sleep(60)
library_module.np.save = slow_save
library.remove([library.ids[0]])
"""


def test_killed_update_leaves_the_old_library(world, tmp_path):
    _, bundle, _, engine = world
    before = _fresh(world, tmp_path)
    ids_before = before.ids
    embeddings_before = np.array(before.embeddings)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE"}
    process = subprocess.Popen(
        [sys.executable, "-c", CRASH_SCRIPT, str(bundle), str(tmp_path / "library")],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout.readline().strip() == "writing"
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(30)
    after = Library.open(tmp_path / "library")
    assert after.ids == ids_before
    np.testing.assert_array_equal(np.asarray(after.embeddings), embeddings_before)
    assert after.search_text(engine, "a person walks", k=1)
    # the next writer clears the crashed writer's leftovers
    after.remove([ids_before[0]])
    assert not [p for p in (tmp_path / "library").iterdir() if p.name.endswith(".partial")]


def test_cli_index_and_search(world, tmp_path):
    _, bundle, data, _ = world

    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "backend", *args], cwd=REPO, capture_output=True, text=True, timeout=120
        )

    made = run("index", str(data), "--library", str(tmp_path / "cli-lib"), "--bundle", str(bundle))
    assert made.returncode == 0, made.stderr
    assert "indexed 8 motions" in made.stdout
    found = run("search", "a person walks", "--library", str(tmp_path / "cli-lib"), "-k", "3", "--bundle", str(bundle))
    assert found.returncode == 0, found.stderr
    lines = found.stdout.strip().splitlines()
    assert len(lines) == 3 and "a person walks number" in lines[0]
    missing = run("search", "x", "--library", str(tmp_path / "nowhere"), "--bundle", str(bundle))
    assert missing.returncode == 2 and "not a motion library" in missing.stderr


def test_top_k_equals_a_full_sort_with_ties_in_file_order(tmp_path):
    rng = np.random.default_rng(0)
    count, dims = 5000, 16
    embeddings = rng.normal(size=(count, dims))
    embeddings = (embeddings / np.linalg.norm(embeddings, axis=-1, keepdims=True)).astype(np.float32)
    embeddings[100:120] = embeddings[7]  # exact ties
    items = [Item(id=str(i), source="", frames=40, fps=20.0, captions=[f"c{i}"]) for i in range(count)]
    library = Library(tmp_path, {"bundle_hash": "x"}, embeddings, items)
    for _ in range(5):
        probe = rng.normal(size=dims)
        probe = (probe / np.linalg.norm(probe)).astype(np.float32)
        full = embeddings.astype(np.float64) @ probe  # independent of the library's product
        expected = np.lexsort((np.arange(count), -full))[:10]
        hits = library.best(probe, k=10)
        assert [int(h.id) for h in hits] == expected.tolist()
        np.testing.assert_allclose([h.score for h in hits], full[expected], atol=1e-6)
    assert len(library.best(probe, k=count + 5)) == count
    tied = library.best(embeddings[7], k=30)
    assert [int(h.id) for h in tied[:21]] == [7] + list(range(100, 120))
    with pytest.raises(ValueError, match="shape"):
        library.best(np.ones((2, dims), dtype=np.float32), k=3)


def test_added_motions_are_kept_for_reembedding_and_removed_with_their_item(world, tmp_path):
    _, _, data, engine = world
    library = create_library(tmp_path / "posted", engine, [])
    assert len(library) == 0 and library.search_text(engine, "a person walks") == []
    motion = np.load(data / "new_joint_vecs" / "000001.npy")
    library = library.add_motions(engine, [("take", motion, ["a take"], ["blender"])])
    assert (library.items[0].source, library.items[0].base) == ("motions/take.npy", "library")
    stored = library.source_path(library.items[0])
    assert stored.parent == (tmp_path / "posted" / "motions").resolve() and stored.is_file()
    other = Engine(make_tiny_bundle(tmp_path / "other", seed=5))
    again = open_library(tmp_path / "posted", other)  # re-embeds from the kept motion
    np.testing.assert_allclose(again.embeddings[0], other.embed_motion([motion], pooled=True)[0], atol=1e-5)
    with pytest.raises(LibraryError, match="id"):
        again.add_motions(other, [("../evil", motion, [], [])])
    again.remove(["take"])
    assert not stored.exists()


def test_refused_duplicate_motion_leaves_the_existing_file_and_library_untouched(world, tmp_path):
    _, _, data, engine = world
    first = np.load(data / "new_joint_vecs" / "000001.npy")
    other = np.load(data / "new_joint_vecs" / "000004.npy")
    library = create_library(tmp_path / "posted", engine, []).add_motions(engine, [("take", first, ["a take"], [])])
    stored = library.source_path(library.items[0])
    before = stored.read_bytes()
    with pytest.raises(LibraryError, match="already in the library.*take"):
        library.add_motions(engine, [("fresh", other, [], []), ("take", other, ["overwrite"], [])])
    assert stored.read_bytes() == before
    assert not (tmp_path / "posted" / "motions" / "fresh.npy").exists()  # nothing of the refused batch is kept
    with pytest.raises(LibraryError, match="more than once"):
        library.add_motions(engine, [("twin", first, [], []), ("twin", other, [], [])])
    assert not (tmp_path / "posted" / "motions" / "twin.npy").exists()
    # a stale copy of the library object (another writer added the id since) is refused the same way
    stale = Library.open(tmp_path / "posted")
    library.add_motions(engine, [("late", first, [], [])])
    late_bytes = (tmp_path / "posted" / "motions" / "late.npy").read_bytes()
    with pytest.raises(LibraryError, match="already in the library"):
        stale.add_motions(engine, [("late", other, [], [])])
    assert (tmp_path / "posted" / "motions" / "late.npy").read_bytes() == late_bytes
    reopened = Library.open(tmp_path / "posted")
    assert reopened.ids == ["take", "late"] and reopened.items[0].captions == ["a take"]
    np.testing.assert_array_equal(np.load(stored), first.astype(np.float32))


def _write_format_1_library(path: Path, engine, data: Path) -> list[str]:
    """A library as format 1 wrote it: (N, Q, D) per-query embeddings, max-over-queries."""
    ids = sorted(p.stem for p in (data / "new_joint_vecs").glob("*.npy"))
    sources = [data / "new_joint_vecs" / f"{i}.npy" for i in ids]
    queries = engine.embed_motion([np.load(s) for s in sources])
    generation = path / "gen-000003"
    generation.mkdir(parents=True)
    np.save(generation / "embeddings.npy", queries)
    (generation / "items.jsonl").write_text(
        "".join(
            json.dumps({"id": i, "source": str(s), "frames": 10, "fps": 20.0, "captions": [f"clip {i}"], "tags": []})
            + "\n"
            for i, s in zip(ids, sources)
        )
    )
    (path / "manifest.json").write_text(
        json.dumps(
            {
                "format_version": 1,
                "bundle_hash": engine.bundle.hash,
                "skeleton": "t2m",
                "similarity": "max_over_queries",
                "count": len(ids),
                "generation": generation.name,
                "dims": {"queries": int(queries.shape[1]), "embedding": int(queries.shape[2])},
            }
        )
    )
    return ids


def test_format_1_library_is_upgraded_to_pooled_embeddings(world, tmp_path):
    _, _, data, engine = world
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    ids = _write_format_1_library(tmp_path / "old", engine, copy)
    with pytest.raises(LegacyLibraryError, match="format_version 1.*open_library"):
        Library.open(tmp_path / "old")
    shutil.rmtree(copy / "new_joint_vecs")  # same bundle: the stored queries suffice, no source is read
    upgraded = open_library(tmp_path / "old", engine)
    assert upgraded.ids == ids and upgraded.manifest["format_version"] == 3
    fresh = _fresh(world, tmp_path, "fresh")  # embedded from scratch by the current format
    np.testing.assert_allclose(np.asarray(upgraded.embeddings), np.asarray(fresh.embeddings), atol=1e-6)
    # the format 1 generation stays for one more commit, for readers that were opening it
    assert sorted(p.name for p in (tmp_path / "old").iterdir() if p.name.startswith("gen-")) == [
        "gen-000003",
        "gen-000004",
    ]
    assert upgraded.manifest["generation"] == "gen-000004"
    assert Library.open(tmp_path / "old").ids == ids  # upgraded on disk, once
    hits = upgraded.search_text(engine, "a person walks", k=3)
    assert [h.id for h in hits] == [h.id for h in fresh.search_text(engine, "a person walks", k=3)]


def test_format_1_library_of_another_bundle_is_reembedded(world, tmp_path):
    _, _, data, engine = world
    _write_format_1_library(tmp_path / "old", engine, data)
    other = Engine(make_tiny_bundle(tmp_path / "other", seed=6))
    upgraded = open_library(tmp_path / "old", other)
    assert upgraded.bundle_hash == other.bundle.hash and upgraded.manifest["format_version"] == 3
    expected = other.embed_motion([np.load(data / "new_joint_vecs" / f"{i}.npy") for i in upgraded.ids], pooled=True)
    np.testing.assert_allclose(np.asarray(upgraded.embeddings), expected, atol=1e-5)


def test_a_reader_whose_generation_vanishes_mid_open_reads_the_new_one(world, tmp_path, monkeypatch):
    """Readers take no lock: two commits landing between a reader's manifest read and its data read
    remove the generation it was opening; it opens the current one instead of failing."""
    import backend.library as library_module

    _, _, data, engine = world
    library = _fresh(world, tmp_path)
    motion = np.load(data / "new_joint_vecs" / "000001.npy")
    real_load, raced = np.load, []

    def load_after_two_commits(*args, **kwargs):
        if not raced:
            raced.append(True)
            Library.open(tmp_path / "library").add_motions(engine, [("one", motion, [], [])])
            Library.open(tmp_path / "library").add_motions(engine, [("two", motion, [], [])])
        return real_load(*args, **kwargs)

    monkeypatch.setattr(library_module.np, "load", load_after_two_commits)
    reopened = Library.open(tmp_path / "library")
    monkeypatch.setattr(library_module.np, "load", real_load)
    assert raced and reopened.ids[-2:] == ["one", "two"] and len(reopened) == len(library) + 2


def test_texts_that_could_not_be_written_back_are_refused(world, tmp_path):
    _, _, data, engine = world
    library = create_library(tmp_path / "texts", engine, [])
    motion = np.load(data / "new_joint_vecs" / "000001.npy")
    for captions, tags in ((["walk \ud800"], []), ([], ["bell\u0007"])):
        with pytest.raises(LibraryError, match="surrogate|control character"):
            library.add_motions(engine, [("take", motion, captions, tags)])
    assert len(Library.open(tmp_path / "texts")) == 0


def test_creating_a_library_twice_is_refused_and_generation_folders_follow_the_umask(world, tmp_path):
    from backend.library import LibraryExistsError

    _, _, _, engine = world
    library = create_library(tmp_path / "made", engine, [])
    with pytest.raises(LibraryExistsError, match="already holds a library"):
        create_library(tmp_path / "made", engine, [])
    umask = os.umask(0)
    os.umask(umask)
    mode = (tmp_path / "made" / library.manifest["generation"]).stat().st_mode & 0o777
    assert mode == 0o777 & ~umask


def _write_bvh_folder(folder: Path) -> None:
    from backend.motion.bvh import write_bvh
    from backend.motion.synthetic import random_motion

    (folder / "takes").mkdir(parents=True)
    write_bvh(folder / "short.bvh", random_motion("t2m", 60, seed=1), position_channels="root")
    write_bvh(folder / "takes" / "long take.bvh", random_motion("t2m", 300, seed=2), fps=20.0, position_channels="root")
    (folder / "notes.txt").write_text("not a motion")


def test_a_folder_of_bvh_files_becomes_a_library(world, tmp_path):
    from backend.library import build_from_bvh_folder, bvh_items, load_item_motion

    _, _, _, engine = world
    _write_bvh_folder(tmp_path / "mocap")
    items = bvh_items(tmp_path / "mocap")
    assert [i.id for i in items] == ["short", "takes-long-take-p1", "takes-long-take-p2"]
    assert [(i.start, i.end) for i in items] == [(0, 60), (0, 151), (150, 300)]
    assert items[2].tags == ["file:takes/long take.bvh", "time:7.50-14.95s"]
    piece = load_item_motion(items[2])
    assert piece.shape == (150, 22, 3)
    library = build_from_bvh_folder(tmp_path / "mocap", tmp_path / "lib", engine)
    assert library.ids == [i.id for i in items]
    # the library holds no copy: it reads the files in place, and a piece searches as itself
    assert not (tmp_path / "lib" / "motions").exists() or not any((tmp_path / "lib" / "motions").iterdir())
    hit = library.search_motion(engine, piece, k=1)[0]
    assert hit.id == "takes-long-take-p2" and hit.score > 0.999


def test_a_bvh_folder_with_an_unknown_skeleton_names_the_file(world, tmp_path):
    from backend.library import bvh_items

    _write_bvh_folder(tmp_path / "mocap")
    path = tmp_path / "mocap" / "short.bvh"
    path.write_text(path.read_text().replace("L_Elbow", "LeftElbowThing"))
    with pytest.raises(LibraryError, match=r"short\.bvh: matches no known skeleton: .*t2m lacks L_Elbow"):
        bvh_items(tmp_path / "mocap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LibraryError, match="no .bvh files"):
        bvh_items(tmp_path / "empty")


# -- issue #37: damaged libraries, files outside the library, retried adds, BVH folders -------------------
def _generation(library_path: Path) -> Path:
    return library_path / json.loads((library_path / "manifest.json").read_text())["generation"]


@pytest.mark.parametrize("file", ["embeddings.npy", "items.jsonl"])
def test_a_damaged_library_file_is_a_library_error_naming_it(world, tmp_path, file):
    """Item 4: a folder where a generation's file should be (or a file that cannot be read) is a
    LibraryError naming the file (the service answers 409), not an IsADirectoryError (a 500)."""
    _fresh(world, tmp_path)
    target = _generation(tmp_path / "library") / file
    target.unlink()
    target.mkdir()
    with pytest.raises(LibraryError, match=re.escape(str(target))):
        Library.open(tmp_path / "library")


@pytest.mark.parametrize("manifest_change", [{"count": "eight"}, {"dims": []}, {"bundle_hash": None}, {"root": 5}])
def test_a_manifest_of_the_wrong_shape_is_a_library_error(world, tmp_path, manifest_change):
    _fresh(world, tmp_path)
    path = tmp_path / "library" / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **manifest_change}))
    with pytest.raises(LibraryError, match="manifest.json"):
        Library.open(tmp_path / "library")
    path.write_text("[1, 2]")
    with pytest.raises(LibraryError, match="expected a JSON object"):
        Library.open(tmp_path / "library")


def test_a_generation_must_be_a_folder_of_the_library_itself(world, tmp_path):
    """Item 5: a manifest pointing at ../other/gen-NNNNNN (or at a link out of the library) would serve
    another library."""
    _fresh(world, tmp_path, "library")
    other = _fresh(world, tmp_path, "other")
    manifest_path = tmp_path / "library" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for generation in (f"../other/{other.manifest['generation']}", "/tmp", "gen-1"):
        manifest_path.write_text(json.dumps({**manifest, "generation": generation}))
        with pytest.raises(LibraryError, match="not a folder of the library"):
            Library.open(tmp_path / "library")
    shutil.rmtree(tmp_path / "library" / manifest["generation"])
    os.symlink(tmp_path / "other" / other.manifest["generation"], tmp_path / "library" / manifest["generation"])
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(LibraryError, match="leads outside the library"):
        Library.open(tmp_path / "library")


def _rewrite_items(library_path: Path, change) -> None:
    items_file = _generation(library_path) / "items.jsonl"
    items = [json.loads(line) for line in items_file.read_text().splitlines()]
    change(items)
    items_file.write_text("".join(json.dumps(i) + "\n" for i in items))


@pytest.mark.parametrize("source", ["../secret.npy", "/etc/passwd", "new_joint_vecs/../../secret.npy", ""])
def test_a_source_outside_the_root_is_refused(world, tmp_path, source):
    _fresh(world, tmp_path)
    _rewrite_items(tmp_path / "library", lambda items: items[0].update(source=source))
    with pytest.raises(LibraryError, match="points outside the library's root"):
        Library.open(tmp_path / "library")


def test_a_source_that_links_out_of_the_root_is_not_read(world, tmp_path):
    _, _, data, engine = world
    root = tmp_path / "data"
    shutil.copytree(data, root)
    library = build_from_humanml3d(root, tmp_path / "library", engine)
    secret = tmp_path / "secret.npy"
    np.save(secret, np.zeros((10, 263), dtype=np.float32))
    (root / "new_joint_vecs" / "000000.npy").unlink()
    os.symlink(secret, root / "new_joint_vecs" / "000000.npy")
    with pytest.raises(LibraryError, match="resolves to .*secret.npy, outside the library's root"):
        library.load_motion(library.items[0])
    assert library.load_motion(library.items[1]).shape[1] == 263  # the others still read


def test_a_library_moved_with_its_root_keeps_working_and_one_moved_alone_finds_it(world, tmp_path):
    """Item 5: sources are relative to the indexed root, recorded both ways: a copy of the library and
    its root together works; the library alone still finds the root at its absolute path; neither
    there says which root is missing."""
    _, _, data, engine = world
    project = tmp_path / "project"
    shutil.copytree(data, project / "data")
    build_from_humanml3d(project / "data", project / "library", engine)
    expected = np.load(project / "data" / "new_joint_vecs" / "000003.npy")
    shutil.copytree(project, tmp_path / "copied")  # library and root together
    shutil.rmtree(project / "data")  # the original root is gone: only the relative one can serve
    copied = open_library(tmp_path / "copied" / "library", engine)
    assert copied.root() == (tmp_path / "copied" / "data").resolve()
    np.testing.assert_array_equal(copied.load_motion(copied.item("000003")), expected)
    shutil.move(tmp_path / "copied" / "library", tmp_path / "alone")  # the library alone, the root stays
    shutil.copytree(tmp_path / "copied" / "data", project / "data")  # ... where it was indexed
    alone = Library.open(tmp_path / "alone")
    np.testing.assert_array_equal(alone.load_motion(alone.item("000003")), expected)
    shutil.rmtree(project / "data")
    with pytest.raises(LibraryError, match=f"indexed root {re.escape(str(project / 'data'))} is missing"):
        alone.load_motion(alone.item("000003"))
    assert alone.search_text(engine, "a person walks", k=2)  # searching needs no source


def test_motions_added_through_the_api_are_copied_into_the_library(world, tmp_path):
    _, _, data, engine = world
    source = tmp_path / "extra.npy"
    np.save(source, np.load(data / "new_joint_vecs" / "000002.npy"))
    library = create_library(tmp_path / "library", engine, [])
    library = library.add(engine, [Item(id="extra", source=str(source), frames=10, fps=20.0, captions=["x"])])
    item = library.item("extra")
    assert (item.source, item.base) == ("motions/extra.npy", "library") and library.root_record is None
    source.unlink()  # the library holds its own copy
    np.testing.assert_array_equal(library.load_motion(item), np.load(data / "new_joint_vecs" / "000002.npy"))
    shutil.move(tmp_path / "library", tmp_path / "moved")
    moved = Library.open(tmp_path / "moved")
    assert moved.load_motion(moved.item("extra")).shape[1] == 263


def test_a_retried_add_of_the_same_motions_succeeds_and_a_different_one_is_refused(world, tmp_path):
    """Item 7: an add whose first attempt committed (its answer lost) sent again is accepted as is."""
    _, _, data, engine = world
    first, other = (np.load(data / "new_joint_vecs" / f"00000{i}.npy") for i in (1, 4))
    library = create_library(tmp_path / "posted", engine, [])
    library = library.add_motions(engine, [("take", first, ["a take"], ["t"])])
    generation = library.manifest["generation"]
    again = library.add_motions(engine, [("take", first, ["a take"], ["t"])])
    assert again.ids == ["take"] and again.manifest["generation"] == generation  # nothing written
    more = again.add_motions(engine, [("take", first, ["a take"], ["t"]), ("second", other, [], [])])
    assert more.ids == ["take", "second"]
    for changed in (
        [("take", other, ["a take"], ["t"])],
        [("take", first, ["another"], ["t"])],
        [("take", first, ["a take"], [])],
    ):
        with pytest.raises(LibraryError, match="already in the library"):
            more.add_motions(engine, changed)


def test_a_format_2_library_is_upgraded_to_relative_sources(world, tmp_path):
    _, _, data, engine = world
    root = tmp_path / "data"
    shutil.copytree(data, root)
    library = build_from_humanml3d(root, tmp_path / "library", engine)
    library.add_motions(engine, [("posted", np.load(root / "new_joint_vecs" / "000001.npy"), [], [])])
    # as format 2 wrote it: absolute sources, no root, no base
    opened = Library.open(tmp_path / "library")
    manifest_path = tmp_path / "library" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest_path.write_text(json.dumps({**{k: v for k, v in manifest.items() if k != "root"}, "format_version": 2}))

    def absolute(items):
        for item in items:
            base = (tmp_path / "library") if item.pop("base") == "library" else root
            item["source"] = str((base / item["source"]).resolve())

    _rewrite_items(tmp_path / "library", absolute)
    with pytest.raises(LegacyLibraryError, match="format_version 2"):
        Library.open(tmp_path / "library")
    upgraded = open_library(tmp_path / "library", engine)
    assert upgraded.manifest["format_version"] == 3 and upgraded.ids == opened.ids
    assert upgraded.root() == (root / "new_joint_vecs").resolve()
    assert [(i.source, i.base) for i in upgraded.items[-2:]] == [
        ("000007.npy", "root"),
        ("motions/posted.npy", "library"),
    ]
    np.testing.assert_allclose(np.asarray(upgraded.embeddings), np.asarray(opened.embeddings))


def test_a_library_is_deleted_whole_and_its_indexed_files_stay(world, tmp_path):
    from backend.library import delete_library

    _, _, data, engine = world
    library = _fresh(world, tmp_path)
    library.add_motions(engine, [("posted", np.load(data / "new_joint_vecs" / "000001.npy"), [], [])])
    delete_library(tmp_path / "library")
    assert not (tmp_path / "library").exists() and not list(tmp_path.glob(".library.*"))
    assert (data / "new_joint_vecs" / "000001.npy").is_file()
    with pytest.raises(LibraryError, match="not a motion library"):
        delete_library(tmp_path / "library")
    with pytest.raises(LibraryError, match="removed"):  # a writer that held the old object fails cleanly
        library.remove([library.ids[0]])
    assert not (tmp_path / "library").exists()


def test_a_bvh_folder_is_the_root_and_adding_it_again_adds_only_new_takes(world, tmp_path):
    from backend.library import IndexingCancelled, index_bvh_folder
    from backend.motion.bvh import write_bvh
    from backend.motion.synthetic import random_motion

    _, _, _, engine = world
    _write_bvh_folder(tmp_path / "mocap")
    library = index_bvh_folder(tmp_path / "mocap", tmp_path / "lib", engine)
    assert library.root() == (tmp_path / "mocap").resolve()
    assert [i.source for i in library.items] == ["short.bvh", "takes/long take.bvh", "takes/long take.bvh"]
    same = index_bvh_folder(tmp_path / "mocap", tmp_path / "lib", engine, mode="add")
    assert same.ids == library.ids and same.manifest["generation"] == library.manifest["generation"]
    write_bvh(tmp_path / "mocap" / "takes" / "new.bvh", random_motion("t2m", 40, seed=3), position_channels="root")
    stages = []
    grown = index_bvh_folder(
        tmp_path / "mocap" / "takes",
        tmp_path / "lib",
        engine,
        mode="add",
        progress=lambda done, total, stage: stages.append(stage),
    )
    assert grown.ids == library.ids + ["new"] and grown.item("new").source == "takes/new.bvh"
    assert "reading" in stages and "embedding" in stages
    (tmp_path / "elsewhere").mkdir()
    write_bvh(tmp_path / "elsewhere" / "x.bvh", random_motion("t2m", 40, seed=4), position_channels="root")
    with pytest.raises(LibraryError, match="outside library 'lib''s indexed root"):
        index_bvh_folder(tmp_path / "elsewhere", tmp_path / "lib", engine, mode="add")

    def cancel(done, total, stage):
        if stage == "embedding":
            raise IndexingCancelled()

    with pytest.raises(IndexingCancelled):
        index_bvh_folder(tmp_path / "elsewhere", tmp_path / "lib", engine, mode="replace", progress=cancel)
    assert Library.open(tmp_path / "lib").ids == grown.ids  # nothing of the cancelled run was written
    replaced = index_bvh_folder(tmp_path / "elsewhere", tmp_path / "lib", engine, mode="replace")
    assert replaced.ids == ["x"] and replaced.root() == (tmp_path / "elsewhere").resolve()
    create_library(tmp_path / "posted", engine, [])  # no root yet: the folder becomes it
    assert index_bvh_folder(tmp_path / "elsewhere", tmp_path / "posted", engine, mode="add").ids == ["x"]


def test_indexing_a_folder_too_large_to_be_a_folder_of_takes_stops_at_once(tmp_path, monkeypatch):
    import backend.library as library_module
    from backend.library import bvh_items

    _write_bvh_folder(tmp_path / "mocap")
    monkeypatch.setattr(library_module, "MAX_SCANNED_FILES", 3)
    with pytest.raises(LibraryError, match="holds more than 3 files and folders; choose the folder"):
        bvh_items(tmp_path / "mocap")
