"""LaMP for Blender: generate, caption and search human motion from text.

Loads as an extension (Blender 4.2+, blender_manifest.toml) and as a legacy add-on (bl_info, Blender
3.4 to 4.1). Every import is relative: an installed extension lives under bl_ext.<repo>.lamp_blender.
Only the pure-numpy modules (skeleton_data, armature_math, retarget, bone_maps) import without bpy.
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
    from . import operators, preferences

    return preferences.CLASSES + operators.CLASSES


def register():
    import bpy

    for cls in _classes():
        bpy.utils.register_class(cls)


def unregister():
    import bpy

    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
