"""Add-on preferences: where the backend lives and how it is started (backend_process.py starts it;
session.py turns these into its configuration). bl_idname is the package, which differs between a legacy add-on ("lamp_blender")
and an installed extension ("bl_ext.<repo>.lamp_blender")."""

from __future__ import annotations

import bpy

try:  # written into the zip by `python -m lamp_blender.headless.build`; absent in a plain checkout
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
    checkout: bpy.props.StringProperty(
        name="Checkout",
        description="Folder of the LaMP checkout that holds the backend package (empty: found from the interpreter, "
        "<checkout>/.venv/bin/python)",
        subtype="DIR_PATH",
    )
    library_root: bpy.props.StringProperty(
        name="Libraries",
        description="Folder whose sub-folders are the motion libraries the backend serves "
        "(empty: <checkout>/libraries)",
        subtype="DIR_PATH",
    )
    device: bpy.props.EnumProperty(
        name="Device",
        items=[
            ("auto", "Automatic", "The backend uses a GPU when it finds one (CUDA, Apple MPS), else the CPU"),
            ("cpu", "CPU", "Run the models on the CPU (CUDA GPUs are hidden from the backend process)"),
        ],
        default="auto",
    )
    precision: bpy.props.EnumProperty(
        name="Precision",
        description="Arithmetic of text-to-motion decoding (takes effect when the backend restarts)",
        items=[
            ("fp32", "fp32", "The precision the bundle's results were measured in"),
            (
                "bf16",
                "bf16",
                "bf16 matrix products: can be faster for large batches on a GPU or a CPU with AMX / "
                "AVX512-BF16, slower where bf16 is emulated; other samples for the same seed",
            ),
        ],
        default="fp32",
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
        layout.prop(self, "checkout")
        layout.prop(self, "bundle")
        layout.prop(self, "library_root")
        row = layout.row()
        row.prop(self, "device")
        row.prop(self, "precision")
        row.prop(self, "port")
        layout.prop(self, "autostart")
        from .session import SESSION

        process = SESSION.process
        row = layout.row()
        if process is not None and process.running:
            row.label(text=f"Backend running (pid {process.pid}, port {process.client.port})", icon="CHECKMARK")
            row.operator("lamp.backend_stop", text="Stop")
            row.operator("lamp.backend_start", text="Restart")
        else:
            row.label(text="Backend not running", icon="X")
            row.operator("lamp.backend_start", text="Start")
        if process is not None and process.last_report:
            layout.label(text=process.last_report, icon="INFO")


def get_preferences(context):
    """This add-on's preferences, or None when it is not registered as an add-on (e.g. imported)."""
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


CLASSES = (LampPreferences,)
