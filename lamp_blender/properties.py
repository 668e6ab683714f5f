"""The sidebar's settings, stored on the scene (`scene.lamp`), and the search results list."""

from __future__ import annotations

import bpy

from . import limits


def _is_armature(self, obj) -> bool:
    return obj.type == "ARMATURE"


class LampSearchHit(bpy.types.PropertyGroup):
    motion_id: bpy.props.StringProperty(name="Id")
    score: bpy.props.FloatProperty(name="Score")
    caption: bpy.props.StringProperty(name="Caption")
    library: bpy.props.StringProperty(name="Library")


class LampSettings(bpy.types.PropertyGroup):
    prompt: bpy.props.StringProperty(name="Prompt", description="What the motion should show, in plain words")
    seconds: bpy.props.FloatProperty(
        name="Seconds",
        description=f"Length of the motion in seconds (at most {limits.MAX_SECONDS:g} s: {limits.MAX_FRAMES} frames "
        f"at {limits.FPS:g} fps)",
        default=4.0,
        min=limits.MIN_SECONDS,
        max=limits.MAX_SECONDS,
    )
    seed: bpy.props.IntProperty(
        name="Seed", description="Random seed of the first sample (the next ones use seed + 1, ...)", default=0, min=0
    )
    use_bundle_defaults: bpy.props.BoolProperty(
        name="Bundle defaults",
        description="Use the guidance and iterations the model bundle was tuned with",
        default=True,
    )
    guidance: bpy.props.FloatProperty(
        name="Guidance",
        description="Classifier-free guidance (0: purely conditional; higher follows the prompt more closely)",
        default=4.0,
        min=0.0,
        soft_max=limits.SOFT_MAX_GUIDANCE,
    )
    iterations: bpy.props.IntProperty(
        name="Iterations",
        description="Decoding iterations of the masked transformer",
        default=10,
        min=1,
        max=limits.MAX_ITERATIONS,
    )
    samples: bpy.props.IntProperty(
        name="Samples",
        description="How many motions to make (one action each)",
        default=1,
        min=1,
        max=limits.MAX_SAMPLES,
    )
    rank_samples: bpy.props.BoolProperty(
        name="Best Match First",
        description="With several samples, order them by how well LaMP matches each to the prompt: the best "
        "one becomes the armature's action",
        default=True,
    )
    foot_lock: bpy.props.BoolProperty(
        name="Foot Lock",
        description="Pin planted feet where they landed (generated feet slide); off leaves them as generated. "
        "Used by Generate, Continue and In-between; each action records it as 'lamp_foot_lock'",
        default=True,
    )
    target: bpy.props.PointerProperty(
        name="Armature",
        type=bpy.types.Object,
        poll=_is_armature,
        description="Armature to animate (empty: the active armature, or a new SMPL-style one)",
    )
    continue_seconds: bpy.props.FloatProperty(
        name="Add seconds",
        description="How much motion to add at the end of the active action",
        default=2.0,
        min=limits.MIN_CONTINUE_SECONDS,
        max=limits.MAX_CONTINUE_SECONDS,
    )
    inbetween_first: bpy.props.IntProperty(
        name="From frame", description="First frame of the action to regenerate", default=20, min=1
    )
    inbetween_last: bpy.props.IntProperty(
        name="To frame", description="Last frame of the action to regenerate", default=40, min=1
    )
    search_text: bpy.props.StringProperty(name="Search", description="Describe the motion to look for")
    library: bpy.props.StringProperty(
        name="Library",
        description="Name of the motion library (a folder of the backend's libraries)",
        default="default",
    )
    k: bpy.props.IntProperty(
        name="Results", description="How many motions a search returns", default=10, min=1, max=limits.MAX_K
    )
    hits: bpy.props.CollectionProperty(type=LampSearchHit)
    hit_index: bpy.props.IntProperty(default=0)
    no_close_match: bpy.props.BoolProperty(
        name="No Close Match",
        default=False,
        description="The last text search's best result is below the bundle's calibrated search score: the "
        "library holds nothing close to the search text",
    )


CLASSES = (LampSearchHit, LampSettings)


def register() -> None:
    bpy.types.Scene.lamp = bpy.props.PointerProperty(type=LampSettings)


def unregister() -> None:
    del bpy.types.Scene.lamp
