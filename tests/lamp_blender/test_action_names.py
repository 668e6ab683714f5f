"""Action names (issue 38 item 4): short, from the prompt (or a library hit's caption), "#seed" only
where it tells samples or takes apart, a " (2)" after that, and never Blender's ".001"; a request
of 16 samples is reported in one short line."""

from __future__ import annotations

import numpy as np

from lamp_blender import motions


def test_a_name_is_the_prompt_cut_at_a_word():
    assert motions.action_name("a person walks") == "a person walks"
    long = motions.action_name("a person walks forward, then waves with the right hand")
    assert long == "a person walks forward, then" and len(long) <= motions.MAX_NAME_CHARS
    assert motions.action_name("  someone   jumps \n high ", 3) == "someone jumps high #3"
    assert motions.action_name("x" * 80) == "x" * motions.MAX_NAME_CHARS  # one long word: cut inside
    wide = motions.action_name("ひとが まえに あるいて から みぎてを ふる")
    assert len(wide.encode("utf-8")) <= motions.MAX_NAME_BYTES  # Blender's 63 bytes hold it and " #12345 (99)"


def test_unique_names_take_the_seed_then_a_number():
    taken: set[str] = set()
    for expected in ("a person walks", "a person walks #0", "a person walks #0 (2)", "a person walks #0 (3)"):
        name = motions.unique_action_name("a person walks", 0, several=False, taken=taken)
        assert name == expected
        taken.add(name)
    assert motions.unique_action_name("a person walks", 4, several=True, taken=taken) == "a person walks #4"
    assert (
        motions.unique_action_name("a person walks", None, several=False, taken={"a person walks"})
        == "a person walks (2)"
    )


def _samples(count: int, frames: int = 6):
    rng = np.random.default_rng(count)
    base = np.zeros((frames, 22, 3))
    base[:, :, 1] = np.linspace(0.0, 1.6, 22)[None, :]  # a standing figure's heights, jittered
    return [(seed, base + rng.normal(0, 0.01, size=base.shape)) for seed in range(count)]


def test_generating_the_same_prompt_again_gives_new_names_without_blender_suffixes(bpy):
    def generate(samples):
        _, actions = motions.apply_samples(bpy.context, obj, samples, "a person waves", {"samples": len(samples)})
        return [a.name for a in actions]

    bpy.ops.lamp.create_armature()
    obj = bpy.context.active_object
    assert generate(_samples(1)) == ["a person waves"]
    assert generate(_samples(1)) == ["a person waves #0"]
    assert generate(_samples(1)) == ["a person waves #0 (2)"]
    assert generate(_samples(2)) == ["a person waves #0 (3)", "a person waves #1"]
    names = bpy.data.actions.keys()
    assert len(names) == len(set(names)) == 5
    assert not [n for n in names if n[-4:-3] == "." and n[-3:].isdigit()]  # no ".001"


def test_a_library_hit_is_named_from_its_caption(bpy):
    bpy.ops.lamp.create_armature()
    obj = bpy.context.active_object
    _, actions = motions.apply_samples(
        bpy.context,
        obj,
        _samples(1)[:1],
        "000123",
        {"library_id": "000123"},
        name="a man lifts a heavy box onto a shelf.",
    )
    assert actions[0].name == "a man lifts a heavy box onto a"
    assert actions[0]["lamp_library_id"] == "000123"


def test_sixteen_samples_are_one_short_report_line(bpy):
    from lamp_blender.backend_operators import LAMP_OT_generate

    settings = bpy.context.scene.lamp
    settings.prompt, settings.samples, settings.seed, settings.seconds = "a person waves", 16, 3, 0.4
    bpy.ops.lamp.create_armature()
    prepared = LAMP_OT_generate.prepare(None, bpy.context)  # the operator's own request and apply step
    rng = np.random.default_rng(0)
    samples = [
        {"seed": 3 + i, "joints": _samples(1, frames=8)[0][1] + rng.normal(0, 0.001, size=(8, 22, 3))}
        for i in range(16)
    ]
    message = prepared.apply(bpy.context, {"samples": samples, "guidance": 0.0, "iterations": 10, "fps": 20})
    assert "\n" not in message and len(message) < 140, message
    assert message.startswith(
        "generated 16 action(s) on 'LaMP_SMPL': 'a person waves #3' and 15 more (seeds 3 to 18)"
    ), message
    assert len([a for a in bpy.data.actions if a.get("lamp_prompt") == "a person waves"]) == 16


def test_a_few_actions_are_all_named():
    class Action(dict):
        def __init__(self, name, seed):
            super().__init__(lamp_seed=seed)
            self.name = name

    two = [Action("walk #0", 0), Action("walk #1", 1)]
    assert motions.describe_actions(two) == "'walk #0', 'walk #1'"
    many = [Action(f"walk #{s}", s) for s in (5, 2, 9, 3)]
    assert motions.describe_actions(many) == "'walk #5' and 3 more (seeds 2 to 9)"
