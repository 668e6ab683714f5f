"""Counts in a caption, taken out of the words and kept as numbers (the T2M's `count_tokens`).

A sentence encoder places number words by how they are used, not by their value: LaMP's pooled
embedding of "a person claps five times" lies nearest "three times" (cosine 0.96), then "four"
and "six", so a generator conditioned on it cannot reach a count it never saw with that action.
`extract_counts` replaces each count in a caption by "several" (once / twice / thrice and
"N time(s)" by "several times") and returns the values in order, so the words say what is
repeated and the values say how often; `count_features` is the smooth encoding of a value that
the model reads.

What counts: "once", "twice", "thrice"; a number word (zero to ninety-nine, hyphenated or not) or
numeral of 2 or more, whatever follows it ("seven steps", "5 claps", "90 degrees"); a one only as
"one time" / "1 time", since "one hand" or "one leg" names a body part, not a repetition.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

_UNITS = {
    "zero": 0,
    "one": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
    "eleven": 11,
    "twelve": 12,
    "thirteen": 13,
    "fourteen": 14,
    "fifteen": 15,
    "sixteen": 16,
    "seventeen": 17,
    "eighteen": 18,
    "nineteen": 19,
}
_TENS = {"twenty": 20, "thirty": 30, "forty": 40, "fifty": 50, "sixty": 60, "seventy": 70, "eighty": 80, "ninety": 90}
_ADVERBS = {"once": 1, "twice": 2, "thrice": 3}

_UNIT_WORDS = "|".join(sorted(_UNITS, key=len, reverse=True))
_TEN_WORDS = "|".join(_TENS)
_NUMBER = rf"(?:\d+(?:\.\d+)?|(?:{_TEN_WORDS})(?:[- ](?:{_UNIT_WORDS}))?|{_UNIT_WORDS})"
_PATTERN = re.compile(
    rf"\b(?:(?P<adverb>once|twice|thrice)|(?P<number>{_NUMBER})(?P<times>\s+times?\b)?)\b", re.IGNORECASE
)

REPLACEMENT = "several"
COUNT_FEATURES = 2  # len(count_features(n))


class CountedText(NamedTuple):
    text: str  # the caption with its counts replaced (see the module docstring)
    counts: tuple[float, ...]  # their values, in the order they appear


def number_value(word: str) -> float:
    """The value of a numeral ("7", "2.5") or number word ("seven", "twenty-one", "twenty one")."""
    word = word.lower()
    if word[0].isdigit():
        return float(word)
    parts = re.split(r"[- ]", word)
    if parts[0] in _TENS:
        return float(_TENS[parts[0]] + (_UNITS[parts[1]] if len(parts) > 1 else 0))
    return float(_UNITS[parts[0]])


def extract_counts(text: str) -> CountedText:
    """The caption with its counts replaced by "several", and their values in order."""
    counts: list[float] = []

    def replace(match: re.Match) -> str:
        if match.group("adverb"):
            counts.append(float(_ADVERBS[match.group("adverb").lower()]))
            return f"{REPLACEMENT} times"
        value = number_value(match.group("number"))
        times = match.group("times")
        if value < 2 and not times:  # "one hand", "one leg": not a repetition
            return match.group(0)
        counts.append(value)
        return f"{REPLACEMENT} times" if times else REPLACEMENT

    return CountedText(_PATTERN.sub(replace, text), tuple(counts))


def count_features(value: float) -> tuple[float, ...]:
    """A smooth, bounded encoding of a count, so that a model that saw 4 and 6 can place 5 between
    them: log(1 + n) and n / (n + 10)."""
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"a count must be a finite number >= 0; got {value}")
    return (math.log1p(value), value / (value + 10.0))
