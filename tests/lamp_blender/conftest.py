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
