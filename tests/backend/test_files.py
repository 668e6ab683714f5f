"""Atomic writes: the file appears whole or not at all, with the mode a plain write would give it."""

from __future__ import annotations

import os

import pytest

from backend.files import atomic_write, atomic_write_text


def _umask() -> int:
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def test_a_new_file_gets_the_umask_mode_and_an_existing_file_keeps_its_own(tmp_path):
    path = atomic_write_text(tmp_path / "clip.json", "{}")
    assert path.read_text() == "{}"
    assert path.stat().st_mode & 0o777 == 0o666 & ~_umask()  # not mkstemp's 0o600
    path.chmod(0o640)
    atomic_write_text(path, "[]")
    assert path.read_text() == "[]" and path.stat().st_mode & 0o777 == 0o640


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = atomic_write_text(tmp_path / "motion.bvh", "old")

    def broken(handle):
        handle.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, broken)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["motion.bvh"]
