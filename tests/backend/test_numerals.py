"""backend.models.numerals: which words are counts, what the caption becomes, and the encoding."""

from __future__ import annotations

import pytest

from backend.models.numerals import count_features, extract_counts, number_value


@pytest.mark.parametrize(
    "text,expected_text,counts",
    [
        ("a person claps five times", "a person claps several times", (5,)),
        ("A person takes 7 steps forward.", "A person takes several steps forward.", (7,)),
        ("someone jumps twice, then claps 3 times", "someone jumps several times, then claps several times", (2, 3)),
        ("a person waves once", "a person waves several times", (1,)),
        ("a person bows one time", "a person bows several times", (1,)),
        ("Thrice the person squats", "several times the person squats", (3,)),
        (
            "a man turns 90 degrees and walks twenty-one steps",
            "a man turns several degrees and walks several steps",
            (90, 21),
        ),
        ("a person walks forward thirty two steps", "a person walks forward several steps", (32,)),
    ],
)
def test_counts_are_taken_out_of_the_words_in_order(text, expected_text, counts):
    counted = extract_counts(text)
    assert counted.text == expected_text
    assert counted.counts == tuple(float(c) for c in counts)


@pytest.mark.parametrize(
    "text",
    [
        "a person hops on one leg",
        "someone raises one hand",
        "a person walks forward",
        "the person is someone who stands",
        "a person is done",
        "someone bones",
    ],
)
def test_words_that_are_not_counts_stay(text):
    assert extract_counts(text) == (text, ())


def test_one_is_a_count_only_as_one_time():
    assert extract_counts("a person raises one hand once").counts == (1.0,)
    assert extract_counts("a person raises one hand once").text == "a person raises one hand several times"


def test_number_values():
    assert [number_value(w) for w in ("7", "2.5", "seven", "Twelve", "twenty-one", "ninety nine", "forty")] == [
        7.0,
        2.5,
        7.0,
        12.0,
        21.0,
        99.0,
        40.0,
    ]


def test_count_features_are_increasing_and_bounded():
    features = [count_features(n) for n in (0, 1, 2, 3, 4, 5, 6, 7, 180)]
    for low, high in zip(features, features[1:]):
        assert all(a < b for a, b in zip(low, high))
    assert features[0] == (0.0, 0.0) and all(f[1] < 1.0 for f in features)
    # 5 lies strictly between 4 and 6 in every feature, which is what lets a model interpolate
    assert all(a < b < c for a, b, c in zip(count_features(4), count_features(5), count_features(6)))
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="count"):
            count_features(bad)
