"""The batch's files and output (issue 38 item 6): `--bvh a/b/c/` makes every missing folder, what
Blender's exporters print names the files the user asked for (never the temporary ones written first),
16 samples are reported in one line, and a Python without numpy is told which package to install."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lamp_blender.headless import batch

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "LAMP_BACKEND_PYTHON": sys.executable}
TEMPORARY = re.compile(r"\.[^/\s'\"]+\.\d+\.[0-9a-f]{8}\.(bvh|fbx|blend|npy|json)")  # _atomic_export's names


def _run(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(command, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=300)


def test_missing_folders_are_made_and_no_temporary_name_is_printed(bpy, tiny_backend_files, tmp_path):
    pytest.importorskip("torch", reason="the backend needs torch")
    bundle, _ = tiny_backend_files
    out = tmp_path / "a" / "b" / "walk.blend"
    completed = _run(
        [
            sys.executable,
            "-m",
            "lamp_blender.headless.batch",
            "--prompt",
            "a person walks",
            "--seconds",
            "1",
            "--samples",
            "16",
            "--bundle",
            str(bundle),
            "--out",
            str(out),
            "--bvh",
            str(tmp_path / "bvh" / "c" / "d") + "/",
            "--fbx",
            str(tmp_path / "fbx" / "one"),
            "--summary",
            str(tmp_path / "s" / "t" / "summary.json"),
        ],
        REPO,
    )
    assert completed.returncode == 0, completed.stdout[-2000:] + completed.stderr[-2000:]
    assert out.is_file() and (tmp_path / "s" / "t" / "summary.json").is_file()
    assert len(list((tmp_path / "bvh" / "c" / "d").glob("*.bvh"))) == 16
    assert len(list((tmp_path / "fbx" / "one").glob("*.fbx"))) == 16
    for folder in (out.parent, tmp_path / "bvh" / "c" / "d", tmp_path / "fbx" / "one"):
        assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]  # no temporary file left
    output = completed.stdout + completed.stderr
    assert not TEMPORARY.search(output), TEMPORARY.search(output).group(0)
    assert "BVH Exported: " + str(tmp_path / "bvh" / "c" / "d") in completed.stdout  # Blender's line, renamed
    assert f'Saved copy as "{out.name}"' in completed.stdout
    # sixteen samples: one short line for the batch, not sixteen names
    line = next(text for text in completed.stdout.splitlines() if "more (seeds 0 to 15)" in text)
    assert line == "lamp batch: [1/1] 'a person walks #0' and 15 more (seeds 0 to 15): 20 frames", line


@pytest.mark.skipif(shutil.which("blender") is None, reason="no blender binary (apt-get install blender python3-numpy)")
def test_blender_3_4s_exporter_lines_name_the_final_files(bpy, tiny_backend_files, tmp_path):
    pytest.importorskip("torch", reason="the backend needs torch")
    bundle, _ = tiny_backend_files
    completed = _run(
        [
            "blender",
            "-b",
            "--factory-startup",
            "--python-exit-code",
            "1",
            "--python",
            str(REPO / "lamp_blender" / "headless" / "batch.py"),
            "--",
            "--prompt",
            "a person jumps",
            "--seconds",
            "1",
            "--bundle",
            str(bundle),
            "--out",
            str(tmp_path / "x" / "jump.blend"),
            "--bvh",
            str(tmp_path / "y" / "z" / "jump.bvh"),
        ],
        tmp_path,
    )
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-2000:]
    assert (tmp_path / "x" / "jump.blend").is_file() and (tmp_path / "y" / "z" / "jump.bvh").is_file()
    assert not TEMPORARY.search(completed.stdout + completed.stderr), completed.stdout[-2000:]
    assert f"BVH Exported: {tmp_path / 'y' / 'z' / 'jump.bvh'}" in completed.stdout


def test_a_file_in_the_way_of_a_folder_is_a_usage_error(tmp_path):
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder")
    args = batch.build_parser().parse_args(
        ["--prompt", "walk", "--out", str(tmp_path / "x.blend"), "--bvh", str(blocker / "sub" / "dir")]
    )
    with pytest.raises(batch.UsageError, match=r"--bvh .*taken is a file, not a folder"):
        batch.check_arguments(args)
    args = batch.build_parser().parse_args(
        [
            "--prompt",
            "walk",
            "--out",
            str(tmp_path / "new" / "deep" / "x.blend"),
            "--bvh",
            str(tmp_path / "a" / "b" / "c"),
        ]
    )
    batch.check_arguments(args)  # missing folders: fine, made when written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # checking makes nothing


@pytest.mark.skipif(os.name == "nt" or os.geteuid() == 0, reason="root may write anywhere")
def test_a_folder_that_cannot_be_written_is_a_usage_error(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        args = batch.build_parser().parse_args(["--prompt", "walk", "--out", str(locked / "a" / "x.blend")])
        with pytest.raises(batch.UsageError, match="permission denied"):
            batch.check_arguments(args)
    finally:
        locked.chmod(0o700)


NO_NUMPY = (
    "import sys; sys.modules['numpy'] = None\n"  # import numpy now fails as if it were not installed
    "from lamp_blender.headless import batch\n"
    "sys.exit(batch.main(sys.argv[1:]))\n"
)


def test_without_numpy_the_batch_names_the_package_before_starting_anything(tmp_path):
    completed = _run(
        [sys.executable, "-c", NO_NUMPY, "--prompt", "a person walks", "--out", str(tmp_path / "x.blend")], REPO
    )
    assert completed.returncode == 1, completed.stdout + completed.stderr
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1 and "python3-numpy" in lines[0] and "apt-get install python3-numpy" in lines[0], lines
    assert sys.executable in lines[0]
    assert "starting the backend" not in completed.stdout and list(tmp_path.iterdir()) == []


@pytest.mark.skipif(shutil.which("blender") is None, reason="no blender binary (apt-get install blender python3-numpy)")
def test_debian_blender_without_numpy_names_the_package(tmp_path):
    completed = _run(
        [
            "blender",
            "-b",
            "--factory-startup",
            "--python-exit-code",
            "1",
            "--python-expr",
            "import sys; sys.modules['numpy'] = None",
            "--python",
            str(REPO / "lamp_blender" / "headless" / "batch.py"),
            "--",
            "--prompt",
            "a person walks",
            "--out",
            str(tmp_path / "x.blend"),
        ],
        tmp_path,
    )
    assert completed.returncode == 1, completed.stdout[-2000:] + completed.stderr[-2000:]
    assert "error: numpy is missing" in completed.stderr and "python3-numpy" in completed.stderr, completed.stderr
    assert not (tmp_path / "x.blend").exists()
