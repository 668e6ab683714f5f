"""Fixtures for tests that drive the real bpy module: lamp_blender registered once, an empty file
before every test (read_homefile keeps add-ons registered; read_factory_settings would not)."""

import pytest


@pytest.fixture(scope="session")
def bpy_module():
    bpy = pytest.importorskip("bpy", reason="the bpy module (Blender as a Python module) is not installed")
    import lamp_blender

    lamp_blender.register()
    yield bpy
    lamp_blender.unregister()


@pytest.fixture
def bpy(bpy_module):
    bpy_module.ops.wm.read_homefile(use_empty=True)
    return bpy_module


@pytest.fixture(scope="session")
def tiny_backend_files(tmp_path_factory):
    """(bundle, library root) for a real backend: a tiny random vq + lamp + t2m bundle (no m2t) and a
    library "clips" of six random feature clips."""
    pytest.importorskip("torch", reason="the backend needs torch")
    from backend.library import build_from_humanml3d
    from backend.service.engine import Engine
    from tests.backend.bundle_helpers import make_tiny_full_bundle, write_tiny_humanml3d

    root = tmp_path_factory.mktemp("lamp_backend")
    bundle = make_tiny_full_bundle(root)
    data = write_tiny_humanml3d(root / "data", count=6)
    build_from_humanml3d(data, root / "libraries" / "clips", Engine(bundle))
    return bundle, root / "libraries"


@pytest.fixture(scope="session")
def lamp_backend(tiny_backend_files):
    """One running backend process for the whole session (restarted by nobody: crash tests make their own)."""
    from lamp_blender.backend_process import BackendProcess
    from tests.lamp_blender.backend_helpers import backend_config

    process = BackendProcess(backend_config(*tiny_backend_files))
    process.start()
    yield process
    process.stop()


@pytest.fixture
def backend_session(lamp_backend):
    """lamp_blender's session using the shared backend for one test (then back to no backend)."""
    from lamp_blender.session import SESSION

    SESSION.adopt(lamp_backend)
    yield lamp_backend
    SESSION.detach()  # the shared process outlives the test
