"""Sequences in the file: the segments a sequence is made of (timeline markers, the Sequence panel's
list, a sequence file) and the one action made of the backend's answer. Shared by the Sequence
operator and the batch script. The segments are checked here as the backend checks them (at most
64, each at least 0.4 s, 300 s in all), so a bad one is reported before anything is sent, naming
the marker, the list row or the file's line; the action is written only once the whole answer is
there and fits the armature."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from . import action_compat, motions, rig, skeleton_data
from .limits import MAX_SEGMENTS, MAX_TOTAL_SECONDS, MIN_SEGMENT_SECONDS

# Blender names the markers it adds itself F_01, F_24, ...: those are no prompts
DEFAULT_MARKER_NAME = re.compile(r"^F_\d+$")


@dataclass(frozen=True)
class Segment:
    prompt: str
    seconds: float


def check_segments(segments: list[Segment], names: list[str]) -> list[Segment]:
    """`segments` if the backend can make them, else ValueError naming the one at fault by its
    entry in `names` ("marker 'a person waves' at frame 41", "row 3", "line 7")."""
    if not segments:
        raise ValueError("a sequence needs at least one segment")
    if len(segments) > MAX_SEGMENTS:
        raise ValueError(f"{len(segments)} segments: a sequence has at most {MAX_SEGMENTS}")
    for segment, name in zip(segments, names):
        if not segment.prompt.strip():
            raise ValueError(f"{name}: the prompt is empty")
        if not segment.seconds >= MIN_SEGMENT_SECONDS - 1e-9:
            raise ValueError(
                f"{name}: {segment.seconds:.2f} s is shorter than the {MIN_SEGMENT_SECONDS:g} s a segment needs"
            )
    total = sum(segment.seconds for segment in segments)
    if total > MAX_TOTAL_SECONDS + 1e-9:
        raise ValueError(f"the segments last {total:.1f} s: a sequence lasts at most {MAX_TOTAL_SECONDS:g} s")
    return segments


def read_sequence_text(text: str) -> list[Segment]:
    """Segments of a sequence file: one `seconds<TAB>prompt` a line, blank lines and lines starting
    with # skipped (the backend's `generate --sequence` format); ValueError naming the line."""
    segments, names = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        seconds, tab, prompt = line.partition("\t")
        if not tab:
            raise ValueError(f"line {number}: expected seconds, a tab and the prompt; got {line!r}")
        try:
            value = float(seconds)
        except ValueError:
            raise ValueError(f"line {number}: {seconds!r} is not a number of seconds") from None
        if not np.isfinite(value):
            raise ValueError(f"line {number}: {seconds!r} is not a number of seconds")
        segments.append(Segment(prompt.strip(), value))
        names.append(f"line {number}")
    return check_segments(segments, names)


def prompt_markers(scene) -> list:
    """The scene's timeline markers that name a prompt (not empty, not Blender's own F_12), by frame."""
    return sorted(
        (m for m in scene.timeline_markers if m.name.strip() and not DEFAULT_MARKER_NAME.match(m.name)),
        key=lambda m: m.frame,
    )


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def marker_segments(scene) -> tuple[list[Segment], int]:
    """(segments, first frame) from the prompt markers: each marker starts a segment that runs to
    the next one, the last to the scene's end frame. ValueError naming the marker at fault."""
    markers = prompt_markers(scene)
    if not markers:
        raise ValueError("no timeline marker names a prompt")
    fps = scene_fps(scene)
    if abs(fps - skeleton_data.FPS) > 1e-6:
        raise ValueError(
            f"the scene plays at {fps:g} fps: set it to {skeleton_data.FPS:g} fps (LaMP's motion rate) "
            "first, so that the markers keep their times and the segments start on them"
        )
    end = scene.frame_end
    segments, names = [], []
    for marker, following in zip(markers, markers[1:] + [None]):
        name = f"marker '{marker.name}' at frame {marker.frame}"
        if following is not None and following.frame == marker.frame:
            raise ValueError(f"{name} and marker '{following.name}' share a frame: move one")
        if marker.frame > end:
            raise ValueError(f"{name} lies past the scene's end (frame {end})")
        last = following.frame if following is not None else end + 1  # the last segment ends with the scene
        segments.append(Segment(marker.name.strip(), (last - marker.frame) / fps))
        names.append(name)
    return check_segments(segments, names), markers[0].frame


def list_segments(items) -> list[Segment]:
    """Segments from the Sequence panel's list (rows with prompt and seconds)."""
    segments = [Segment(item.prompt.strip(), float(item.seconds)) for item in items]
    if not segments:
        raise ValueError("no segment: name prompts in timeline markers, or add rows to the Sequence list")
    return check_segments(segments, [f"row {i + 1} ('{s.prompt}')" for i, s in enumerate(segments)])


def sequence_action_name(prompts: list[str]) -> str:
    """ "a person walks forward (+7)": the first prompt and how many follow."""
    first = motions.action_name(prompts[0])
    return first if len(prompts) == 1 else f"{first} (+{len(prompts) - 1})"


def answer_motion(response: dict) -> tuple[int, np.ndarray, list[dict]]:
    """(seed, joints (T, 22, 3), segments [{text, seconds, start, end}]) of a sequence answer;
    ValueError if malformed."""
    (seed, joints), *_ = motions.sample_joints(response)
    spans = response.get("segments") if isinstance(response, dict) else None
    if not isinstance(spans, list) or not spans:
        raise ValueError("the backend answered the sequence without its segments")
    ends = [0] + [int(span.get("end", -1)) for span in spans]
    starts = [int(span.get("start", -1)) for span in spans]
    if starts != ends[:-1] or ends[-1] != len(joints):
        raise ValueError(
            f"the backend's segments {[(s, e) for s, e in zip(starts, ends[1:])]} do not cover its {len(joints)} frames"
        )
    return seed, joints, spans


def apply_sequence(context, obj, response: dict, frame_start: int, settings: dict, keep_scene_range: bool):
    """The sequence answer as one action on `obj` (None: a new SMPL-style armature) keyed from
    `frame_start` at 20 fps, with each segment's prompt, start frame and seconds as custom
    properties (lamp_segment_prompts, lamp_segment_starts, lamp_segment_seconds), the prompts
    together as lamp_prompt, and `settings` as lamp_<key>. The scene is set to 20 fps; its frame
    range is kept (`keep_scene_range`: the markers' scene) or set to the motion's. Returns
    (armature, action); nothing is written when the answer or the rig is unusable."""
    seed, joints, spans = answer_motion(response)
    created = None
    if obj is None:
        created = obj = rig.create_smpl_armature(context)
    try:
        bone_map, motion = rig.motion_for_rig(obj, joints)
    except rig.RigError:
        if created is not None:
            rig.delete_armature(created)
        raise
    prompts = [str(span["text"]) for span in spans]
    action = rig.write_motion(
        obj, bone_map, motion, sequence_action_name(prompts), frame_start=frame_start, assign=False
    )
    action["lamp_prompt"] = ", then ".join(prompts)
    action["lamp_seed"] = int(seed)
    action["lamp_frames"] = int(len(joints))
    action["lamp_fps"] = float(skeleton_data.FPS)
    action["lamp_segment_prompts"] = prompts
    action["lamp_segment_starts"] = [int(frame_start + int(span["start"])) for span in spans]
    action["lamp_segment_seconds"] = [float(span["seconds"]) for span in spans]
    for key, value in settings.items():
        if value is not None:
            action[f"lamp_{key}"] = value
    action_compat.assign(obj, action)
    scene = context.scene
    if keep_scene_range:
        scene.render.fps, scene.render.fps_base = int(skeleton_data.FPS), 1.0
    else:
        rig.set_scene_rate(scene, len(joints), frame_start=frame_start)
    return obj, action
