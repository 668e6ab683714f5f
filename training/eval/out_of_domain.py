"""The 30 fixed out-of-domain prompts (issue #38, item 5): motions none of the bundle's data shows,
verbatim as the issue lists them. `python -m training calibrate` generates them to learn how low
LaMP's match of a motion to its prompt goes when the model does not know the motion, and the tests
of the warning use them. Fixed on purpose: a calibration is only comparable across bundles on the
same prompts, so do not edit the list (add a new one beside it instead)."""

from __future__ import annotations

OUT_OF_DOMAIN_PROMPTS: tuple[str, ...] = (
    "a person does a cartwheel",
    "someone swims breaststroke",
    "a man climbs a ladder",
    "a person rides a bicycle",
    "someone juggles three balls",
    "a person plays the guitar",
    "a woman does a handstand",
    "someone crawls on hands and knees",
    "a person rows a boat",
    "a man skis downhill",
    "someone throws a javelin",
    "a person does push-ups",
    "a person lies down and rolls over",
    "someone plays the violin",
    "a man lifts a heavy box onto a shelf",
    "a person plays basketball, dribbling",
    "someone does a backflip",
    "a person paints a wall with a roller",
    "a woman does yoga, the tree pose",
    "someone drinks from a cup",
    "a person types on a keyboard",
    "a man sweeps the floor with a broom",
    "someone throws a frisbee",
    "a person rock-climbs a wall",
    "a person ice-skates in a circle",
    "someone hammers a nail",
    "a person does a somersault",
    "a man mops the floor",
    "someone paddles a kayak",
    "a person golf-swings",
)
