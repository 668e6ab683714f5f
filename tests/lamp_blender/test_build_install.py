"""The extension zip: built by `python -m lamp_blender.headless.build`, valid for Blender's own validator,
installable headless with package_install_files, and its operators run once installed. Blender runs in
a subprocess whose user folders (BLENDER_USER_RESOURCES) are a temporary directory, so the user's
real Blender configuration is never touched."""

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("bpy", reason="the bpy module (Blender as a Python module) is not installed")

REPO = Path(__file__).resolve().parents[2]

INSTALL_SCRIPT = r"""
import json, sys
import bpy, numpy as np
zip_path, work = sys.argv[1], sys.argv[2]
bpy.ops.wm.read_homefile(use_empty=True)
result = {"install": sorted(bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True))}
module = "bl_ext.user_default.lamp_blender"
result["enabled"] = module in bpy.context.preferences.addons
result["backend_python"] = bpy.context.preferences.addons[module].preferences.backend_python
result["module_file"] = sys.modules[module].__file__
result["create"] = sorted(bpy.ops.lamp.create_armature())
np.save(work + "/still.npy", np.load(work + "/source.npy"))
result["import"] = sorted(bpy.ops.lamp.import_joints(filepath=work + "/still.npy"))
result["export"] = sorted(bpy.ops.lamp.export_joints(filepath=work + "/back.npy"))
try:
    bpy.ops.object.select_all(action="DESELECT")
    bpy.context.view_layer.objects.active = None
    bpy.ops.lamp.export_joints(filepath=work + "/never.npy")
    result["no_armature"] = "no error"
except RuntimeError as error:
    result["no_armature"] = str(error)
print("RESULT " + json.dumps(result))
"""

GENERATE_SCRIPT = r"""
import json, sys
import bpy
zip_path, bundle = sys.argv[1], sys.argv[2]
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
prefs = bpy.context.preferences.addons["bl_ext.user_default.lamp_blender"].preferences
prefs.bundle = bundle  # the interpreter (and from it the checkout) come from the zip's defaults
scene = bpy.context.scene
scene.lamp.prompt, scene.lamp.seconds = "a person walks", 1.2
result = {"generate": sorted(bpy.ops.lamp.generate())}
result["actions"] = sorted(a.name for a in bpy.data.actions)
result["stop"] = sorted(bpy.ops.lamp.backend_stop())
print("RESULT " + json.dumps(result))
"""

LEGACY_SCRIPT = r"""
import json, sys
import bpy
import addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
module = addon_utils.enable("lamp_blender", default_set=True)
result = {"loaded": module is not None, "enabled": "lamp_blender" in bpy.context.preferences.addons}
result["create"] = sorted(bpy.ops.lamp.create_armature())
result["backend_python"] = bpy.context.preferences.addons["lamp_blender"].preferences.backend_python
print("RESULT " + json.dumps(result))
"""


def _run_blender_script(script: str, args, user_dir: Path, tmp_path: Path) -> dict:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user_dir))
    env.pop("PYTHONPATH", None)  # the installed copy must work without the checkout on the path
    script_path = tmp_path / "script.py"
    script_path.write_text(script)
    completed = subprocess.run(
        [sys.executable, str(script_path), *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=str(tmp_path),
        timeout=300,
    )
    lines = [line for line in completed.stdout.splitlines() if line.startswith("RESULT ")]
    assert completed.returncode == 0 and lines, completed.stdout[-2000:] + completed.stderr[-2000:]
    return json.loads(lines[-1][len("RESULT ") :])


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    completed = subprocess.run(
        [sys.executable, "-m", "lamp_blender.headless.build", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=str(REPO),
        timeout=300,
    )
    assert completed.returncode == 0, completed.stderr
    zip_path = Path(completed.stdout.strip().splitlines()[-1])
    assert zip_path.is_file() and zip_path.parent == out.resolve()
    return zip_path


def test_zip_holds_the_package_and_defaults(built_zip):
    with zipfile.ZipFile(built_zip) as archive:
        names = set(archive.namelist())
        defaults = archive.read("_defaults.py").decode()
    assert {"blender_manifest.toml", "__init__.py", "rig.py", "retarget.py", "operators.py"} <= names
    assert not any("__pycache__" in n or n.endswith(".pyc") or n.startswith("tests") for n in names)
    package = REPO / "lamp_blender"
    modules = {f.relative_to(package).as_posix() for f in package.rglob("*.py") if "__pycache__" not in f.parts}
    headless = {m for m in modules if m.startswith("headless/")}
    assert {"headless/batch.py", "headless/main_job.py", "headless/build.py"} <= headless
    assert modules - headless <= names  # every add-on module
    assert not [n for n in names if n.split("/")[0] == "headless"]  # the headless tools' folder as a whole
    assert not {"batch.py", "main_job.py", "build.py"} & names
    assert repr(str(REPO / ".venv" / "bin" / "python")) in defaults


def test_zip_passes_blenders_validator(built_zip):
    from lamp_blender.headless.build import find_extension_tool

    completed = subprocess.run(
        [sys.executable, str(find_extension_tool()), "validate", str(built_zip)], capture_output=True, text=True
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr


def test_bad_manifest_is_rejected_by_the_validator(tmp_path):
    from lamp_blender.headless.build import find_extension_tool

    (tmp_path / "__init__.py").write_text("")
    manifest = (REPO / "blender_manifest.toml").read_text()
    broken = re.sub(r'(?m)^version = ".*"$', 'version = "one"', manifest)
    assert broken != manifest
    (tmp_path / "blender_manifest.toml").write_text(broken)
    completed = subprocess.run(
        [sys.executable, str(find_extension_tool()), "validate", str(tmp_path)], capture_output=True, text=True
    )
    assert completed.returncode != 0


def test_installed_extension_runs_its_operators(built_zip, tmp_path):
    import numpy as np

    from backend.motion.synthetic import random_motion

    user_dir = tmp_path / "blender_user"
    work = tmp_path / "work"
    work.mkdir()
    np.save(work / "source.npy", random_motion("t2m", 25, seed=0).astype(np.float32))
    result = _run_blender_script(INSTALL_SCRIPT, [built_zip, work], user_dir, tmp_path)
    assert result["install"] == ["FINISHED"] and result["enabled"]
    assert Path(result["module_file"]).resolve().is_relative_to(user_dir.resolve())  # installed in the temp dir
    assert result["backend_python"] == str(REPO / ".venv" / "bin" / "python")
    assert result["create"] == result["import"] == result["export"] == ["FINISHED"]
    assert np.load(work / "back.npy").shape == (25, 22, 3)
    assert "select an armature" in result["no_armature"]
    assert not (work / "never.npy").exists()


def test_loads_as_a_legacy_addon(tmp_path):
    user_dir = tmp_path / "blender_user"
    addons = user_dir / "scripts" / "addons"
    shutil.copytree(REPO / "lamp_blender", addons / "lamp_blender", ignore=shutil.ignore_patterns("__pycache__"))
    result = _run_blender_script(LEGACY_SCRIPT, [], user_dir, tmp_path)
    assert result["loaded"] and result["enabled"] and result["create"] == ["FINISHED"]
    assert result["backend_python"] == ""  # no build step, no baked-in default


def test_installed_extension_generates_with_the_backend_its_preferences_name(built_zip, tiny_backend_files, tmp_path):
    bundle, _ = tiny_backend_files
    result = _run_blender_script(GENERATE_SCRIPT, [built_zip, bundle], tmp_path / "blender_user", tmp_path)
    assert result == {"generate": ["FINISHED"], "actions": ["a person walks"], "stop": ["FINISHED"]}
