"""Long text in the sidebar: wrapped to the region's width instead of cut to "Capt...ahead.".

Blender's labels never wrap, and a Python panel cannot ask how wide a string will be drawn without
changing the shared font's size (blf), so the width is estimated from the advance of each character
in Blender's UI font at its default 11 px (Blender 3.4's DejaVu Sans and 4.2 / 5.0's Inter, measured
with blf: the wider of the two; tests/lamp_blender/test_ui_text.py checks the table against blf).
Widths are in UI units: pixels at a UI scale of 1. No bpy import: the panel passes its context in.
"""

from __future__ import annotations

# Advance in px at 11 px of the wider of Blender's two UI fonts, by character.
_ADVANCE_GROUPS = {
    3: " ',.:;ijl\u2019\u00a0",
    4: "!()/[\\]frt|",
    5: '"I_`',
    6: "?JLaceksvxyz\u00e9",
    7: "$*-0123456789BEFKPRSTYZbdghnopqu{}\u00fc",
    8: "&ACDGHNOQUVX",
    9: "#+<=>^w~",
    10: "Mm",
    11: "%@W\u2014\u2026",
}
_ADVANCE = {char: width for width, chars in _ADVANCE_GROUPS.items() for char in chars}
_OTHER_LATIN = 8  # accented and other letters not in the table: about a capital's width
_WIDE = 11  # CJK and other full-width characters

DEFAULT_SIDEBAR_UNITS = 220  # Blender 3.4 to 4.x: UI_SIDEBAR_PANEL_WIDTH (a newer Blender's is wider)
# What the sidebar takes from the region's width around a label's text: the tab strip (one widget
# unit, 20), the panel's margins and inner space (2 x 8 each) and the label's own padding (2 x 6).
# Measured in Debian's Blender 3.4 at the default width: a label with an icon has 136 units of text.
SIDEBAR_CHROME_UNITS = 64
ICON_UNITS = 20  # a label's icon and the gap after it
BOX_UNITS = 12  # a box's inner margins


def text_width(text: str) -> float:
    """Estimated drawn width of `text` in UI units (never less than Blender draws it, within a few %)."""
    return float(sum(_ADVANCE.get(char, _WIDE if ord(char) >= 0x2E80 else _OTHER_LATIN) for char in text))


def wrap(text: str, width: float) -> list[str]:
    """`text` in lines that each fit `width` UI units, broken at spaces but not at no-break spaces
    (U+00A0: "3\u00a0s" stays together; a word longer than a line is broken inside); at least one
    line (an empty one for empty text)."""
    if width <= 0:
        raise ValueError(f"the width to wrap to must be positive; got {width}")
    lines: list[str] = []
    for paragraph in text.splitlines() or [""]:
        line = ""
        for word in paragraph.replace("\t", " ").split(" "):
            if not word:
                continue
            candidate = f"{line} {word}" if line else word
            if text_width(candidate) <= width:
                line = candidate
                continue
            if line:
                lines.append(line)
            line = ""
            while text_width(word) > width:  # a word wider than a line: cut it where it overflows
                cut = _longest_fitting(word, width)
                lines.append(word[:cut])
                word = word[cut:]
            line = word
        lines.append(line)
    return lines


def _longest_fitting(word: str, width: float) -> int:
    total = 0.0
    for index, char in enumerate(word):
        total += text_width(char)
        if total > width:
            return max(index, 1)
    return len(word)


def fits(text: str, width: float) -> bool:
    return text_width(text) <= width


def ui_scale(context) -> float:
    """Pixels per UI unit: the resolution scale times the pixel size (HiDPI). Outside a window
    (background, the bpy module) Blender reports 0 and this falls back to the preference, else 1."""
    preferences = getattr(context, "preferences", None)
    system = getattr(preferences, "system", None)
    scale = float(getattr(system, "ui_scale", 0.0) or 0.0)
    if scale <= 0.0:
        scale = float(getattr(getattr(preferences, "view", None), "ui_scale", 1.0) or 1.0)
        scale *= float(getattr(system, "pixel_size", 1.0) or 1.0)
    return scale


def region_units(context) -> float:
    """The width of the region the panel draws in, in UI units (the default sidebar's where there
    is no region to ask: panels drawn by tests or scripts)."""
    region = getattr(context, "region", None)
    width = getattr(region, "width", 0) if region is not None else 0
    if width is None or width <= 1:  # a hidden region reports 1
        return float(DEFAULT_SIDEBAR_UNITS)
    return width / ui_scale(context)


def label_units(context, icon: bool = False, boxed: bool = False, indent: float = 0.0) -> float:
    """The width a label's text has in the sidebar: the region's, less the panel's chrome, an icon, a box."""
    units = region_units(context) - SIDEBAR_CHROME_UNITS - indent
    if icon:
        units -= ICON_UNITS
    if boxed:
        units -= BOX_UNITS
    return max(units, 40.0)  # a region dragged very narrow still gets a few characters a line


def label_wrapped(layout, context, text: str, icon: str = "NONE", boxed: bool = False) -> list[str]:
    """Draw `text` as labels wrapped to the sidebar's width (the icon on the first line, the others
    indented under its text); returns the lines drawn."""
    with_icon = icon != "NONE"
    lines = wrap(text, label_units(context, icon=with_icon, boxed=boxed))
    column = layout.column(align=True)
    for number, line in enumerate(lines):
        if with_icon:
            column.label(text=line, icon=icon if number == 0 else "BLANK1")
        else:
            column.label(text=line)
    return lines
