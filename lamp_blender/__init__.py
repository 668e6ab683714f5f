"""LaMP for Blender: generate, caption and search human motion from text.

Loads as an extension (Blender 4.2+, blender_manifest.toml) and as a legacy add-on (bl_info, Blender
3.4 to 4.1). Every import is relative: an installed extension lives under bl_ext.<repo>.lamp_blender.
Only the pure-numpy modules (skeleton_data, armature_math, retarget, bone_maps, bone_shapes,
mannequin) and ui_text (the sidebar's text wrapping) import without bpy.
"""

bl_info = {
    "name": "LaMP Motion",
    "author": "LaMP for Blender developers",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Sidebar > LaMP",
    "description": "Generate, caption and search human motion from text with LaMP",
    "category": "Animation",
}


def _classes():
    from . import backend_operators, operators, panel, path_ui, preferences, properties, sequence_ui

    return (
        preferences.CLASSES
        + properties.CLASSES
        + operators.CLASSES
        + backend_operators.CLASSES
        + panel.CLASSES
        + sequence_ui.CLASSES
        + path_ui.CLASSES
    )  # after panel: their sub-panels' parent


def register():
    import bpy

    from . import path_ui, properties, sequence_ui

    for cls in _classes():
        bpy.utils.register_class(cls)
    properties.register()
    sequence_ui.register()
    path_ui.register()
    bpy.app.handlers.load_pre.append(bpy.app.handlers.persistent(_cancel_job_on_load))  # every file load
    _autostart()


def unregister():
    import bpy

    from . import path_ui, properties, sequence_ui
    from .session import SESSION

    SESSION.shutdown()  # stops the backend process
    if _cancel_job_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_cancel_job_on_load)
    path_ui.unregister()
    sequence_ui.unregister()
    properties.unregister()
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)


def _cancel_job_on_load(*_args):
    """Opening another file drops the request in flight: its answer belongs to the old file."""
    from .session import SESSION

    if SESSION.job is not None:
        SESSION.job.cancel()


def _autostart():
    """Start the backend soon after loading when the preferences say so (UI only: a timer, which
    never fires under -b or in the bpy module, runs the start operator once Blender is up)."""
    import bpy

    from . import preferences

    prefs = preferences.get_preferences(bpy.context)
    if prefs is None or not prefs.autostart or bpy.app.background:
        return

    def start():
        # not invoked with a modal Esc watcher: the splash screen is up at this point, and the Esc
        # that closes it would reach the watcher first and cancel the start (the panel's Cancel can)
        if bpy.ops.lamp.backend_start.poll():
            bpy.ops.lamp.backend_start()
        return None

    bpy.app.timers.register(start, first_interval=1.0)
