"""Action specifications of the embedded corpus: what a clip does, before any motion exists.

An `Action` is one family with its parameters (all discrete, so that a writer can hold values
out of training); a `Sequence` is one to three actions performed one after another. The motion
itself comes from `synthesize` (implemented in `training.corpus.synthesis`), which adds the
small continuous variation (tempo, step length, amplitude, posture) that makes clips differ.

Families and their parameters (`param_space()` lists every value; `is_valid` the constraints):

    stand        duration: seconds of idle standing (weight shifts, breathing, small head moves)
    walk/jog/run direction: forward | backward | left | right | clockwise | counterclockwise
                   ("left"/"right" = sideways steps towards the character's left/right;
                   "clockwise"/"counterclockwise" = one full circle, seen from above, Y up)
                 steps: number of foot landings (each landing of either foot is one step)
                 speed: slow | normal | fast
    turn         direction: left | right (left = counter-clockwise seen from above = +yaw about +Y)
                 angle: 90 | 180 degrees, turning in place by stepping
    jump         direction: in_place | forward;  count: number of jumps (take-offs)
    wave         side: left | right | both;  count: side-to-side oscillations of the hand
    raise_arms   side: left | right | both;  hold: seconds the arm(s) stay up
    clap         count: number of times the hands meet
    punch        side: left | right;  count: number of punches with that hand
    kick         side: left | right (the kicking leg);  count: number of kicks
    squat        style: squat (deep, upright torso) | crouch (lower, rounder, hands forward);
                 count: number of times down and up again
    sit          hold: seconds spent sitting on the floor between sitting down and standing up
    bow          depth: slight | deep;  count: number of bows
    look_around  first: left | right (where the head turns first), then the other side
    stretch      hold: seconds the arms stay stretched overhead

Conventions: the character starts at the origin facing +Z, Y is up, +X is the character's left.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

LOCOMOTION_FAMILIES = ("walk", "jog", "run")
FAMILIES: tuple[str, ...] = (
    "stand",
    "walk",
    "jog",
    "run",
    "turn",
    "jump",
    "wave",
    "raise_arms",
    "clap",
    "punch",
    "kick",
    "squat",
    "sit",
    "bow",
    "look_around",
    "stretch",
)

_LOCOMOTION_PARAMS = {
    "direction": ("forward", "backward", "left", "right", "clockwise", "counterclockwise"),
    "steps": (2, 3, 4, 5, 6, 7, 8, 10, 12),
    "speed": ("slow", "normal", "fast"),
}

_PARAM_SPACE: dict[str, dict[str, tuple[Any, ...]]] = {
    "stand": {"duration": (1.0, 2.0, 3.0, 4.0)},
    "walk": _LOCOMOTION_PARAMS,
    "jog": _LOCOMOTION_PARAMS,
    "run": _LOCOMOTION_PARAMS,
    "turn": {"direction": ("left", "right"), "angle": (90, 180)},
    "jump": {"direction": ("in_place", "forward"), "count": (1, 2, 3, 4)},
    "wave": {"side": ("left", "right", "both"), "count": (2, 3, 4, 5)},
    "raise_arms": {"side": ("left", "right", "both"), "hold": (0.5, 1.0, 2.0)},
    "clap": {"count": (1, 2, 3, 4, 5, 6)},
    "punch": {"side": ("left", "right"), "count": (1, 2, 3)},
    "kick": {"side": ("left", "right"), "count": (1, 2)},
    "squat": {"style": ("squat", "crouch"), "count": (1, 2, 3)},
    "sit": {"hold": (1.0, 2.0)},
    "bow": {"depth": ("slight", "deep"), "count": (1, 2)},
    "look_around": {"first": ("left", "right")},
    "stretch": {"hold": (1.0, 2.0)},
}

CIRCLE_DIRECTIONS = ("clockwise", "counterclockwise")
MIN_CIRCLE_STEPS = 8  # a full circle in fewer steps would need an unnatural turn per step
MAX_SECONDS = 9.8
MIN_SECONDS = 2.0
# synthesis varies tempo by at most this factor around the nominal duration
TEMPO_JITTER = 0.06
# a family's actual duration varies around its nominal one (tempo, random step counts of turns,
# per-phase timing); sequences are sampled so that this much longer still fits, and synthesis
# compresses time slightly in the rare case a clip would still exceed MAX_SECONDS
DURATION_MARGIN = 1.12
# default probabilities of sequences of 1, 2 and 3 actions
DEFAULT_LENGTH_PROBS = (0.45, 0.35, 0.20)


def param_space() -> dict[str, dict[str, tuple[Any, ...]]]:
    """Every family's parameters and the values each takes: {family: {param: (values...)}}.

    A fresh copy: a writer may restrict it (drop values to hold them out) and pass the restricted
    space back to `sample_action` / `sample_sequence`. Combinations are further limited by
    `is_valid` (circles need at least MIN_CIRCLE_STEPS steps).
    """
    return {family: {name: tuple(values) for name, values in params.items()} for family, params in _PARAM_SPACE.items()}


@dataclass(frozen=True)
class Action:
    """One family with its parameters, e.g. Action("turn", {"direction": "left", "angle": 90}).

    `params` is stored as a sorted tuple of (name, value) pairs so that actions are hashable and
    compare by value; read values with `action["angle"]` or `action.get("angle")`.
    """

    family: str
    params: tuple[tuple[str, Any], ...] = field(default=())

    def __init__(self, family: str, params: Mapping[str, Any] | tuple[tuple[str, Any], ...] = ()):
        items = dict(params)
        object.__setattr__(self, "family", family)
        object.__setattr__(self, "params", tuple(sorted(items.items())))
        problem = validation_error(self)
        if problem:
            raise ValueError(problem)

    def __getitem__(self, name: str) -> Any:
        for key, value in self.params:
            if key == name:
                return value
        raise KeyError(f"action {self.family!r} has no parameter {name!r}")

    def get(self, name: str, default: Any = None) -> Any:
        return dict(self.params).get(name, default)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able {"family": ..., "params": {...}}."""
        return {"family": self.family, "params": dict(self.params)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Action":
        return cls(data["family"], data.get("params", {}))


@dataclass(frozen=True)
class Sequence:
    """One to three actions performed one after another (the first starts at the origin)."""

    actions: tuple[Action, ...]

    def __post_init__(self):
        object.__setattr__(self, "actions", tuple(self.actions))
        if not 1 <= len(self.actions) <= 3:
            raise ValueError(f"a sequence holds 1 to 3 actions, got {len(self.actions)}")

    @property
    def families(self) -> tuple[str, ...]:
        """The composition order, e.g. ("walk", "turn", "wave")."""
        return tuple(a.family for a in self.actions)

    def key(self) -> list[dict[str, Any]]:
        """JSON-able generator key: [{"family": ..., "params": {...}}, ...] in order."""
        return [a.as_dict() for a in self.actions]

    @classmethod
    def from_key(cls, key: list[Mapping[str, Any]]) -> "Sequence":
        return cls(tuple(Action.from_dict(item) for item in key))


@dataclass
class SynthesizedMotion:
    """A synthesized clip.

    joints:   (T, J, 3) float64 global positions: t2m (22 joints, metres) or kit (21 joints,
              millimetres); Y up; the floor is y = 0 under the soles: a flat foot's joints sit
              above it by `training.corpus.synthesis.sole_offsets(skeleton)` (t2m ankle 0.055 m,
              toe ~0.019 m). The clip starts at the origin facing +Z, +X being the character's left.
              kit: the character keeps its anatomy (KIT's R* joints on its right, toes forward),
              so HumanML3D's facing from KIT's face joints is the direction it faces and walks,
              although KIT's rest offsets put R* at +X (see synthesis/kit.py).
    fps:      frames per second (20 for t2m, 12.5 for kit).
    contacts: {"left": [(start, end), ...], "right": [...]}: sorted, disjoint, half-open frame
              intervals (frames start .. end-1) in which that foot is planted flat; its ankle and
              toe joints do not move during one. Heel and toe roll happen outside them.
    segments: [(action_index, start_frame, end_frame)] half-open, in order, tiling the clip:
              the short pause before an action and idle padding up to MIN_SECONDS belong to the
              preceding action (leading padding to the first).
    sequence: the specification it was made from.
    """

    joints: np.ndarray
    fps: float
    contacts: dict[str, list[tuple[int, int]]]
    segments: list[tuple[int, int, int]]
    sequence: Sequence
    skeleton: str = "t2m"

    def key(self) -> dict[str, Any]:
        """JSON-able sidecar record: {"skeleton", "fps", "frames", "actions": Sequence.key()}."""
        return {
            "skeleton": self.skeleton,
            "fps": self.fps,
            "frames": int(self.joints.shape[0]),
            "actions": self.sequence.key(),
            "segments": [list(map(int, s)) for s in self.segments],
        }


def validation_error(action: Action, space: Mapping[str, Mapping[str, tuple]] | None = None) -> str | None:
    """A message saying what is wrong with `action` (unknown family/parameter/value), or None."""
    space = _PARAM_SPACE if space is None else space
    if action.family not in space:
        return f"unknown action family {action.family!r}: expected one of {list(space)}"
    expected = space[action.family]
    given = dict(action.params)
    if set(given) != set(expected):
        return f"action {action.family!r} takes parameters {sorted(expected)}, got {sorted(given)}"
    for name, value in given.items():
        if value not in expected[name]:
            return f"action {action.family!r}: {name}={value!r} not in {list(expected[name])}"
    if action.family in LOCOMOTION_FAMILIES and given["direction"] in CIRCLE_DIRECTIONS:
        if given["steps"] < MIN_CIRCLE_STEPS:
            return f"action {action.family!r}: a circle needs at least {MIN_CIRCLE_STEPS} steps, got {given['steps']}"
    return None


def is_valid(action: Action, space: Mapping[str, Mapping[str, tuple]] | None = None) -> bool:
    """Whether `action` is a legal combination of values of `space` (default: the full space)."""
    return validation_error(action, space) is None


# Nominal timing (seconds); synthesis scales these by a per-clip tempo within TEMPO_JITTER.
STEP_PERIOD = {  # time between successive foot landings
    "walk": {"slow": 0.66, "normal": 0.56, "fast": 0.48},
    "jog": {"slow": 0.40, "normal": 0.36, "fast": 0.33},
    "run": {"slow": 0.34, "normal": 0.31, "fast": 0.28},
}
GAIT_START_STOP = 0.7  # getting going plus coming to rest


def nominal_duration(action: Action) -> float:
    """Planned duration in seconds of `action` at the nominal tempo."""
    f, p = action.family, dict(action.params)
    if f == "stand":
        return float(p["duration"])
    if f in LOCOMOTION_FAMILIES:
        return p["steps"] * STEP_PERIOD[f][p["speed"]] + GAIT_START_STOP
    if f == "turn":
        return 1.3 if p["angle"] == 90 else 2.1
    if f == "jump":
        return 0.6 + p["count"] * (0.75 if p["direction"] == "in_place" else 0.9) + 0.4
    if f == "wave":
        return 0.6 + p["count"] * 0.45 + 0.6
    if f == "raise_arms":
        return 0.7 + p["hold"] + 0.7
    if f == "clap":
        return 0.6 + p["count"] * 0.42 + 0.5
    if f == "punch":
        return 0.5 + p["count"] * 0.6 + 0.4
    if f == "kick":
        return 0.4 + p["count"] * 1.1 + 0.3
    if f == "squat":
        return 0.3 + p["count"] * (1.7 if p["style"] == "squat" else 1.9)
    if f == "sit":
        return 2.2 + p["hold"] + 2.3
    if f == "bow":
        return 0.3 + p["count"] * (1.5 if p["depth"] == "slight" else 2.0)
    if f == "look_around":
        return 3.2
    if f == "stretch":
        return 1.2 + p["hold"] + 1.1
    raise ValueError(f"unknown action family {f!r}")


TRANSITION_SECONDS = 0.25  # blend between consecutive actions


def nominal_sequence_duration(sequence: Sequence) -> float:
    """Planned duration in seconds of the whole sequence (before padding to MIN_SECONDS)."""
    total = sum(nominal_duration(a) for a in sequence.actions)
    return total + TRANSITION_SECONDS * (len(sequence.actions) - 1)


def fits(sequence: Sequence) -> bool:
    """Whether the sequence fits in MAX_SECONDS with DURATION_MARGIN to spare."""
    return nominal_sequence_duration(sequence) * DURATION_MARGIN <= MAX_SECONDS - 0.15


def sample_action(
    rng: np.random.Generator,
    family: str | None = None,
    space: Mapping[str, Mapping[str, tuple]] | None = None,
) -> Action:
    """One action: the family uniform over `space`'s families (or the given one), every
    parameter uniform over its values, redrawn until `is_valid` holds."""
    space = _PARAM_SPACE if space is None else space
    families = list(space)
    if not families:
        raise ValueError("empty parameter space")
    if family is None:
        family = families[int(rng.integers(len(families)))]
    elif family not in space:
        raise ValueError(f"family {family!r} is not in the parameter space")
    for _ in range(1000):
        params = {}
        for name, values in space[family].items():
            if not values:
                raise ValueError(f"parameter {family}.{name} has no values left")
            params[name] = values[int(rng.integers(len(values)))]
        action = Action.__new__(Action)
        object.__setattr__(action, "family", family)
        object.__setattr__(action, "params", tuple(sorted(params.items())))
        if validation_error(action, space) is None:
            return action
    raise ValueError(f"no valid combination of parameters for {family!r} in the given space")


def sample_sequence(
    rng: np.random.Generator,
    num_actions: int | None = None,
    space: Mapping[str, Mapping[str, tuple]] | None = None,
    length_probs: tuple[float, float, float] = DEFAULT_LENGTH_PROBS,
    families: tuple[str, ...] | None = None,
) -> Sequence:
    """A random sequence of actions.

    Distribution: the number of actions is 1, 2 or 3 with `length_probs` (unless `num_actions`
    is given); each action is `sample_action` (family uniform over `families` or the space's
    families, parameters uniform); two consecutive actions never share a family, "stand" never
    starts or ends a composition of two or more (idle padding is implicit), and the whole sequence
    must `fit` in MAX_SECONDS; otherwise it is redrawn. Deterministic for the generator's state.
    To hold out composition orders, reject sequences by `Sequence.families` and draw again.
    """
    space = _PARAM_SPACE if space is None else space
    pool = tuple(families) if families is not None else tuple(space)
    if not pool:
        raise ValueError("no families to sample from")
    for _ in range(10000):
        n = (
            num_actions
            if num_actions is not None
            else int(rng.choice(3, p=np.asarray(length_probs) / sum(length_probs))) + 1
        )
        if not 1 <= n <= 3:
            raise ValueError(f"num_actions must be 1, 2 or 3, got {n}")
        chosen: list[Action] = []
        for i in range(n):
            options = [f for f in pool if not (chosen and chosen[-1].family == f)]
            if n > 1 and (i == 0 or i == n - 1):
                options = [f for f in options if f != "stand"] or options
            family = options[int(rng.integers(len(options)))]
            chosen.append(sample_action(rng, family, space))
        sequence = Sequence(tuple(chosen))
        if fits(sequence):
            return sequence
    raise ValueError("could not sample a sequence that fits the clip length limits")


def synthesize(sequence: Sequence, rng: np.random.Generator, skeleton: str = "t2m") -> SynthesizedMotion:
    """The motion of `sequence` on `skeleton` ("t2m" or "kit"); see SynthesizedMotion.

    Deterministic for the generator's state. Implemented in training.corpus.synthesis.
    """
    from training.corpus.synthesis.composer import synthesize as _synthesize

    return _synthesize(sequence, rng, skeleton)
