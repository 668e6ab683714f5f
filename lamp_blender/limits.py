"""The add-on's bounds on what it sends, and the check against the limits the running backend serves.

Blender fixes a property's range when the class is registered, before any backend runs, so the
panel's bounds are static: they are these, and the Sequence and Follow Path checks, the batch's
argument checks and the actions read back use the same ones. They are the backend's own limits
(tests/lamp_blender/test_limits.py asserts each is within what /v1/health serves); a backend that
serves stricter ones is caught by `check_served` when an operator runs, before its request is sent.
No bpy and no numpy here: the batch checks its arguments before it knows numpy is there.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

FPS = 20.0  # the motion's rate, both ways: what the backend generates and what it reads
TOKEN_FRAMES = 4  # the backend generates whole 4-frame tokens
MAX_FRAMES = 196  # a motion the backend makes or reads: 9.8 s at 20 fps (actions are read back up to it)

# The Text to Motion panel
MIN_SECONDS = 2 * TOKEN_FRAMES / FPS  # 0.4 s
MAX_SECONDS = MAX_FRAMES / FPS  # 9.8 s
MAX_SAMPLES = 16
MAX_ITERATIONS = 100
SOFT_MAX_GUIDANCE = 10.0  # the slider's end; typed values go up to the backend's limit
# Continue: at least one token, and 8 frames of the action kept as context within the 196
MIN_CONTINUE_SECONDS = TOKEN_FRAMES / FPS  # 0.2 s
MAX_CONTINUE_SECONDS = (MAX_FRAMES - 2 * TOKEN_FRAMES) / FPS  # 9.4 s

# The Motion Library panel
MAX_K = 100

# Sequences (the Sequence panel, the batch's --sequence)
MAX_SEGMENTS = 64
MIN_SEGMENT_SECONDS = 2 * TOKEN_FRAMES / FPS  # 0.4 s
MAX_TOTAL_SECONDS = 300.0
SOFT_MAX_SEGMENT_SECONDS = 30.0

# Paths (Follow Path, the batch's --path): the real limit is 300 s of the prompt's motion, known to the
# backend only once it has measured the prompt's speed
MAX_PATH_POINTS = 4096
MAX_PATH_METRES = 1000.0


@dataclass(frozen=True)
class Asked:
    """A value a request is about to carry: `field` as the user knows it ("Samples", "the prompt
    (characters)"), `limit` the name of the backend's served limit it must keep to (max_* or min_*)."""

    field: str
    limit: str
    value: float


class LimitError(ValueError):
    """The running backend serves a stricter limit than a value the request would carry."""


def check_served(served: Mapping | None, asked: Iterable[Asked]) -> None:
    """LimitError naming the first asked value outside the backend's served `limits` (/v1/health's
    "limits": a max_* limit is the most, a min_* the least); nothing to check against a backend that
    serves none (older than the served limits) or lacks one of them."""
    if not isinstance(served, Mapping):
        return
    for item in asked:
        bound = served.get(item.limit)
        if isinstance(bound, bool) or not isinstance(bound, (int, float)):
            continue
        if item.limit.startswith("min_"):
            if item.value < bound:
                raise LimitError(_message(item, "at least", bound))
        elif item.value > bound:
            raise LimitError(_message(item, "at most", bound))


def _message(item: Asked, relation: str, bound: float) -> str:
    return (
        f"{item.field}: {item.value:g}, but the running backend takes {relation} {bound:g} "
        f"(its {item.limit}); nothing was sent"
    )


def text_chars(field: str, texts: Iterable[str]) -> Asked:
    """The longest of `texts` in characters, against the backend's max_text_chars."""
    return Asked(f"{field} (characters)", "max_text_chars", max((len(t) for t in texts), default=0))


def generation(options: Mapping) -> list[Asked]:
    """Guidance and iterations of a request's generation options, where it sends them (None: the
    bundle's own defaults, nothing to check)."""
    asked = []
    if options.get("guidance") is not None:
        asked.append(Asked("Guidance", "max_guidance", float(options["guidance"])))
    if options.get("iterations") is not None:
        asked.append(Asked("Iterations", "max_iterations", int(options["iterations"])))
    return asked


# What each kind of request carries that the backend bounds (the operators' and the batch's)
def generate_asked(prompt: str, seconds: float | None, samples: int, options: Mapping) -> list[Asked]:
    asked = [text_chars("the prompt", [prompt]), Asked("Samples", "max_samples", samples), *generation(options)]
    return asked + ([Asked("Seconds", "max_seconds", seconds)] if seconds is not None else [])


def inpaint_asked(prompt: str, sent_frames: int, frames: int, options: Mapping) -> list[Asked]:
    """An edit: `sent_frames` of the action as its input, `frames` asked for."""
    return [
        text_chars("the prompt", [prompt]),
        *motion_asked(sent_frames),
        Asked("the frames to make", "max_frames", frames),
        *generation(options),
    ]


def motion_asked(frames: int, field: str = "the action's frames") -> list[Asked]:
    """Joints of an action sent (caption, find similar, an edit's input, a library's motion)."""
    return [Asked(field, "min_joint_frames", frames), Asked(field, "max_frames", frames)]


def search_asked(k: int, text: str | None = None, frames: int | None = None) -> list[Asked]:
    asked = [Asked("Results", "max_k", k)]
    if text is not None:
        asked.append(text_chars("the search text", [text]))
    return asked + (motion_asked(frames) if frames is not None else [])


def library_asked(frames: list[int], captions: list[str], per_request: int) -> list[Asked]:
    """Motions added to a library: each one's frames and captions, `per_request` sent at a time."""
    return [
        *motion_asked(min(frames), "the shortest action's frames"),
        *motion_asked(max(frames), "the longest action's frames"),
        Asked("an action's caption (characters)", "max_stored_text_chars", max(map(len, captions), default=0)),
        Asked("motions sent in one request", "max_added_motions", per_request),
    ]


def sequence_asked(segments: list[tuple[str, float]], options: Mapping) -> list[Asked]:
    """[(prompt, seconds), ...] of a sequence."""
    seconds = [s for _, s in segments]
    return [
        Asked("Segments", "max_segments", len(segments)),
        text_chars("a segment's prompt", [p for p, _ in segments]),
        Asked("the shortest segment's seconds", "min_segment_seconds", min(seconds, default=MIN_SEGMENT_SECONDS)),
        Asked("the sequence's seconds", "max_sequence_seconds", sum(seconds)),
        *generation(options),
    ]


def path_asked(prompt: str, points: int, metres: float, options: Mapping) -> list[Asked]:
    return [
        text_chars("the locomotion prompt", [prompt]),
        Asked("the path's points", "max_path_points", points),
        Asked("the path's length in metres", "max_path_metres", metres),
        *generation(options),
    ]
