"""What counts as a text the models and the libraries can take: a string with something to read,
valid Unicode (no lone surrogates, which no encoder can write), and no control characters except
tab and line breaks. Checked where text enters (the service, the engine, the library), so a bad
character is a clear error naming it instead of a tokenizer traceback or a library that can no
longer be written out."""

from __future__ import annotations

import unicodedata

ALLOWED_CONTROLS = frozenset("\t\n\r")


def text_problem(text: object) -> str | None:
    """Why `text` is not a usable text (one with something to read), or None when it is."""
    if not isinstance(text, str):
        return f"must be a string; got {type(text).__name__}"
    if not text.strip():
        return "must not be empty"
    return encoding_problem(text)


def encoding_problem(text: str) -> str | None:
    """Why `text` could not be stored and written back out as UTF-8 text, or None (an empty
    string is fine: a caption the captioner left empty)."""
    for index, char in enumerate(text):
        if "\ud800" <= char <= "\udfff":
            return f"is not valid Unicode: a lone surrogate U+{ord(char):04X} at character {index}"
        if char not in ALLOWED_CONTROLS and unicodedata.category(char) == "Cc":
            return f"holds the control character U+{ord(char):04X} at character {index}"
    return None


def check_text(text: object, what: str = "text") -> str:
    """`text` itself, or ValueError("<what> <problem>")."""
    problem = text_problem(text)
    if problem is not None:
        raise ValueError(f"{what} {problem}")
    return text  # type: ignore[return-value]
