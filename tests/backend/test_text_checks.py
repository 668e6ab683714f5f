"""Which texts the service, the engine and the libraries take."""

from __future__ import annotations

import pytest

from backend.text_checks import check_text, text_problem


@pytest.mark.parametrize("text", ["a person walks", "walk\tslowly\n", "ein Mensch läuft", "人が歩く", "walk 🚶"])
def test_readable_texts_pass(text):
    assert text_problem(text) is None and check_text(text) == text


@pytest.mark.parametrize(
    "text,words",
    [
        ("", "empty"),
        ("  \n", "empty"),
        (5, "string"),
        ("walk \ud800", "lone surrogate U+D800 at character 5"),
        ("walk\x00", "control character U+0000 at character 4"),
        ("\x1b[2Jwalk", "control character U+001B at character 0"),
    ],
)
def test_unusable_texts_name_the_problem(text, words):
    assert words in text_problem(text)
    with pytest.raises(ValueError, match="^caption 2 "):
        check_text(text, "caption 2")
