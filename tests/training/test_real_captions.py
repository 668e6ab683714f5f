"""Captions from real-data labels, and the readers that judge captions by the same lexicon."""

import numpy as np
import pytest

from training.data.real_captions import (
    STYLE_PHRASES,
    canonical_style,
    captions_for_take,
    content_of_caption,
    side_of_caption,
    styles_in_caption,
)

CONTENTS = [
    "walk",
    "walk-turn-left",
    "walk-turn-right",
    "walk-left",
    "walk-right",
    "walk-back",
    "run",
    "dash",
    "wave",
    "raise",
    "bow",
    "bye",
    "guide",
    "respond",
    "call",
    "punch",
    "kick",
    "slash",
    "dance",
]
SIDED = {"wave", "raise", "bye", "guide", "respond"}


@pytest.mark.parametrize("content", CONTENTS)
def test_every_caption_reads_back_as_its_content_side_and_one_style(content):
    rng = np.random.default_rng(0)
    for side in ("left", "right", "both") if content in SIDED else (None,):
        for style in sorted(STYLE_PHRASES) + ["normal"]:
            captions = captions_for_take(content, style, side, rng, count=6)
            assert len(set(captions)) >= 3  # varied wording
            for caption in captions:
                assert content_of_caption(caption) == content, caption
                if side:
                    assert side_of_caption(caption) == side, caption
                assert styles_in_caption(caption) == ([] if style == "normal" else [style]), caption


def test_style_synonyms_and_plain_captions():
    assert [canonical_style(s) for s in ("tired", "old", "childish", "masculinity", "happy")] == [
        "exhausted",
        "elderly",
        "youthful",
        "masculine",
        "happy",
    ]
    assert styles_in_caption("a person walks forward.") == []
    assert styles_in_caption("an old man walks slowly") == ["elderly"]
    assert content_of_caption("a human is walking") == "walk"
    assert content_of_caption("a person jumps like a ballet dancer") == "dance"
    assert content_of_caption("the person sits down") is None
