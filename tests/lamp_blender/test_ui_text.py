"""Wrapping long sidebar text (lamp_blender.ui_text): lines that fit, nothing lost, and a width
estimate that is never narrower than what Blender's own fonts draw (checked with blf in the bpy module
and in Debian's Blender 3.4)."""

from __future__ import annotations

import json
import shutil
import subprocess
from types import SimpleNamespace

import pytest

from lamp_blender import ui_text

# What the panel shows: captions, progress lines, reports, labels (ASCII and not)
SAMPLES = [
    "a person walks forward, then waves with the right hand and looks straight ahead.",
    "Generating: waiting for the answer (12 s)",
    "the backend stopped (exit code -9: Killed); restarted it",
    "Makes a new SMPL-style armature",
    "Sets the scene to 20 fps",
    "WWWWMMMM mmmm %%%% @@@@",
    "iiii llll ,,,, ....",
    "someone does a café dance — twice… über-slowly",
    "a_person_walks_forward_then_waves_1, score 0.45",
    "Guidance, iterations: the bundle's (shown once the backend runs)",
]


def test_wrapped_lines_fit_and_keep_every_word_in_order():
    for text in SAMPLES:
        for width in (60, 120, 174):
            lines = ui_text.wrap(text, width)
            assert all(ui_text.text_width(line) <= width for line in lines), (text, width, lines)
            assert " ".join(lines).split() == text.split() or "".join(lines).replace(" ", "") == text.replace(" ", "")


def test_a_line_is_filled_before_the_next_starts():
    lines = ui_text.wrap("aaa bbb ccc ddd", ui_text.text_width("aaa bbb"))
    assert lines == ["aaa bbb", "ccc ddd"]


def test_a_word_wider_than_the_line_is_cut_inside():
    word = "a_person_walks_forward_then_waves_with_the_right_hand"
    lines = ui_text.wrap(word, 80)
    assert len(lines) > 1 and "".join(lines) == word
    assert all(ui_text.text_width(line) <= 80 for line in lines)


def test_a_no_break_space_keeps_its_words_on_one_line():
    text = "waiting for the answer (12\u00a0s)"
    width = ui_text.text_width("waiting for the answer (12")
    assert ui_text.wrap(text, width) == ["waiting for the answer", "(12\u00a0s)"]
    assert ui_text.wrap("a\tb  c", 1000) == ["a b c"]


def test_empty_and_multi_line_text():
    assert ui_text.wrap("", 100) == [""]
    assert ui_text.wrap("first line\nsecond", 1000) == ["first line", "second"]
    with pytest.raises(ValueError, match="must be positive"):
        ui_text.wrap("text", 0)


def test_the_width_comes_from_the_region_and_the_ui_scale():
    def context(width, ui_scale, pixel_size=1.0, view_scale=1.0):
        system = SimpleNamespace(ui_scale=ui_scale, pixel_size=pixel_size)
        return SimpleNamespace(
            region=SimpleNamespace(width=width),
            preferences=SimpleNamespace(system=system, view=SimpleNamespace(ui_scale=view_scale)),
        )

    assert ui_text.region_units(context(229, 229 / 220)) == pytest.approx(220)  # Debian's 3.4 under Xvfb
    assert ui_text.region_units(context(440, 2.0)) == pytest.approx(220)  # twice the scale: the same text
    assert ui_text.region_units(context(1, 0.0)) == ui_text.DEFAULT_SIDEBAR_UNITS  # hidden region
    assert ui_text.region_units(SimpleNamespace(region=None)) == ui_text.DEFAULT_SIDEBAR_UNITS
    assert ui_text.ui_scale(context(300, 0.0, pixel_size=2.0, view_scale=1.25)) == pytest.approx(2.5)
    plain = ui_text.label_units(context(229, 229 / 220))
    assert plain == pytest.approx(220 - ui_text.SIDEBAR_CHROME_UNITS)
    assert ui_text.label_units(context(229, 229 / 220), icon=True, boxed=True) == pytest.approx(
        plain - ui_text.ICON_UNITS - ui_text.BOX_UNITS
    )
    wider = ui_text.label_units(context(280 * 1.5, 1.5))
    assert wider > plain


def test_label_wrapped_draws_one_label_a_line_with_the_icon_on_the_first():
    drawn = []

    class Column:
        def label(self, text, icon="NONE"):
            drawn.append((text, icon))

    class Layout:
        def column(self, align=False):
            return Column()

    text = SAMPLES[0]
    lines = ui_text.label_wrapped(Layout(), SimpleNamespace(region=None), text, icon="TEXT")
    assert len(lines) >= 2 and [t for t, _ in drawn] == lines
    assert [icon for _, icon in drawn] == ["TEXT"] + ["BLANK1"] * (len(lines) - 1)


def _check_against(widths: dict[str, float], version: str) -> None:
    for text, drawn in widths.items():
        estimate = ui_text.text_width(text)
        assert estimate >= drawn - 1.0, f"Blender {version} draws {text!r} {drawn} px wide, estimated {estimate}"
        assert estimate <= drawn * 1.25 + 4, f"Blender {version}: {text!r} estimated {estimate}, drawn {drawn}"


def test_the_estimate_covers_the_bpy_modules_font():
    bpy = pytest.importorskip("bpy", reason="the bpy module is not installed")
    import blf

    try:
        blf.size(0, 11)
    except TypeError:  # Blender before 4.0 also takes a dpi
        blf.size(0, 11, 72)
    _check_against({text: blf.dimensions(0, text)[0] for text in SAMPLES}, bpy.app.version_string)


BLF_SCRIPT = r"""
import json, sys
import blf
blf.size(0, 11, 72)
texts = json.loads(sys.argv[sys.argv.index("--") + 1])
print("WIDTHS " + json.dumps({t: blf.dimensions(0, t)[0] for t in texts}))
"""


@pytest.mark.skipif(shutil.which("blender") is None, reason="needs Debian's blender (apt-get install blender)")
def test_the_estimate_covers_debian_blender_3_4s_font(tmp_path):
    script = tmp_path / "blf_widths.py"
    script.write_text(BLF_SCRIPT)
    completed = subprocess.run(
        [
            "blender",
            "-b",
            "--factory-startup",
            "--python-exit-code",
            "1",
            "--python",
            str(script),
            "--",
            json.dumps(SAMPLES),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    line = next((text for text in completed.stdout.splitlines() if text.startswith("WIDTHS ")), None)
    assert line is not None, completed.stdout[-2000:] + completed.stderr[-2000:]
    _check_against(json.loads(line[len("WIDTHS ") :]), "3.4 (Debian)")
