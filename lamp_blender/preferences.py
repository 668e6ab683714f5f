"""Add-on preferences: where the backend lives and how it is started (the process manager that uses
them comes later). bl_idname is the package, which differs between a legacy add-on ("lamp_blender")
and an installed extension ("bl_ext.<repo>.lamp_blender")."""

from __future__ import annotations

import bpy

try:  # written into the zip by `python -m lamp_blender.build`; absent in a plain checkout
    from . import _defaults
except ImportError:  # pragma: no cover - depends on how the package was installed
    _defaults = None

DEFAULT_BACKEND_PYTHON = getattr(_defaults, "BACKEND_PYTHON", "")
DEFAULT_BUNDLE = getattr(_defaults, "BUNDLE", "")


class LampPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    backend_python: bpy.props.StringProperty(
        name="Backend Python",
        description="Python interpreter of the environment that has the LaMP backend (torch) installed",
        subtype="FILE_PATH",
        default=DEFAULT_BACKEND_PYTHON,
    )
    bundle: bpy.props.StringProperty(
        name="Model bundle",
        description="Folder of the model bundle the backend serves (empty: the backend's default)",
        subtype="DIR_PATH",
        default=DEFAULT_BUNDLE,
    )
    device: bpy.props.EnumProperty(
        name="Device",
        items=[
            ("auto", "Automatic", "GPU when the backend finds one, else CPU"),
            ("cpu", "CPU", "Run the models on the CPU"),
            ("cuda", "CUDA", "Run the models on an NVIDIA GPU"),
        ],
        default="auto",
    )
    port: bpy.props.IntProperty(
        name="Port", description="Loopback port of the backend (0: any free port)", default=0, min=0, max=65535
    )
    autostart: bpy.props.BoolProperty(
        name="Start automatically",
        description="Start the backend when Blender loads the add-on, rather than on first use",
        default=False,
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "backend_python")
        layout.prop(self, "bundle")
        row = layout.row()
        row.prop(self, "device")
        row.prop(self, "port")
        layout.prop(self, "autostart")


def get_preferences(context):
    """This add-on's preferences, or None when it is not registered as an add-on (e.g. imported)."""
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


CLASSES = (LampPreferences,)
