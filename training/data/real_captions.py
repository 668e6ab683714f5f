"""Captions for labelled real mocap (content x style), written as HumanML3D's annotators write.

Each caption names the content with the side or direction measured on the take, and at most one
style. A caption without a style word describes the normal style. The style lexicon is shared
with the checkers (`style_of_caption`), with one synonym map for the labels two data sets spell
differently (tired = exhausted, old = elderly, childish = youthful, masculinity = masculine).
"""

from __future__ import annotations

import re

import numpy as np

# label -> canonical style
STYLE_SYNONYMS = {"tired": "exhausted", "old": "elderly", "childish": "youthful", "masculinity": "masculine"}

# canonical style -> (subjects, manners). A subject replaces "a person"; a manner follows the verb
# phrase. Each also carries the words that identify the style in any caption (STYLE_WORDS).
STYLE_PHRASES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "active": (("an energetic person", "a lively person"), ("energetically", "full of energy", "with lots of energy")),
    "elderly": (
        ("an elderly person", "an old man", "an old woman"),
        ("slowly and stiffly like an elderly person", "like an old person"),
    ),
    "exhausted": (
        ("a tired person", "an exhausted person"),
        ("wearily, as if exhausted", "in a tired way", "as if worn out"),
    ),
    "feminine": (("a graceful, feminine person",), ("in a feminine manner", "gracefully, in a feminine way")),
    "masculine": (("a manly person",), ("in a masculine manner", "with broad, masculine movements")),
    "youthful": (("a young person", "a child"), ("in a youthful, bouncy way", "like a child")),
    "happy": (("a happy person", "a cheerful person"), ("happily", "cheerfully")),
    "sad": (("a sad person",), ("sadly", "dejectedly, looking sad")),
    "angry": (("an angry person",), ("angrily", "furiously")),
    "proud": (("a proud person",), ("proudly, chest out", "proudly")),
    "not-confident": (("a timid person", "a shy person"), ("timidly", "shyly, without confidence")),
    "musical": (("a theatrical person",), ("theatrically, as in a musical", "with theatrical flair")),
    "giant": (("a giant",), ("like a giant, heavy and wide", "heavily, like a giant")),
    "chimpira": (("a thug", "a street punk"), ("with a thuggish swagger", "like a swaggering thug")),
}

# words that mark a style in a caption (checked as whole words, after lowercasing)
STYLE_WORDS: dict[str, tuple[str, ...]] = {
    "active": ("energetic", "energetically", "energy", "lively", "active"),
    "elderly": ("elderly", "old", "aged"),
    "exhausted": ("tired", "exhausted", "wearily", "weary", "worn out"),
    "feminine": ("feminine", "graceful", "gracefully"),
    "masculine": ("masculine", "manly"),
    "youthful": ("youthful", "young", "child", "childish", "bouncy"),
    "happy": ("happy", "happily", "cheerful", "cheerfully"),
    "sad": ("sad", "sadly", "dejectedly"),
    "angry": ("angry", "angrily", "furiously"),
    "proud": ("proud", "proudly"),
    "not-confident": ("timid", "timidly", "shy", "shyly", "without confidence"),
    "musical": ("theatrical", "theatrically", "musical"),
    "giant": ("giant",),
    "chimpira": ("thug", "thuggish", "punk"),
}


def canonical_style(label: str) -> str:
    return STYLE_SYNONYMS.get(label, label)


def styles_in_caption(caption: str) -> list[str]:
    """The canonical styles whose words a caption uses (empty: the normal style)."""
    text = " " + re.sub(r"[^a-z' ]+", " ", caption.lower()) + " "
    return [style for style, words in STYLE_WORDS.items() if any(f" {w} " in text for w in words)]


def _hand(side: str | None) -> str:
    return {"left": "the left hand", "right": "the right hand", "both": "both hands"}.get(side or "", "one hand")


def _hands_object(side: str | None) -> str:
    return {"left": "the left arm", "right": "the right arm", "both": "both arms"}.get(side or "", "an arm")


def content_phrases(content: str, side: str | None) -> list[str]:
    """Verb phrases (third person, present) for a content, with its measured side or direction."""
    hand, arm = _hand(side), _hands_object(side)
    phrases = {
        "walk": ["walks forward", "walks straight ahead", "walks forward at a steady pace"],
        "walk-turn-left": [
            "walks forward and turns to the left",
            "walks and makes a left turn",
            "walks forward, turning left as they go",
        ],
        "walk-turn-right": [
            "walks forward and turns to the right",
            "walks and makes a right turn",
            "walks forward, turning right as they go",
        ],
        "walk-left": [
            "walks diagonally forward to the left",
            "walks forward and to the left",
            "walks ahead, heading off to the left",
        ],
        "walk-right": [
            "walks diagonally forward to the right",
            "walks forward and to the right",
            "walks ahead, heading off to the right",
        ],
        "walk-back": ["walks backward", "walks backwards several steps", "steps backward"],
        "run": ["runs forward", "runs straight ahead", "runs forward quickly"],
        "dash": ["sprints forward", "dashes forward at full speed", "sprints straight ahead"],
        "wave": [f"waves with {hand}", f"raises {hand} and waves", f"waves {hand} in the air"],
        "raise": [f"raises {hand} up", f"lifts {arm} up high", f"puts {hand} up in the air"],
        "bow": ["bows", "bows forward", "takes a bow"],
        "bye": [f"waves goodbye with {hand}", f"says goodbye, waving {hand}", f"waves {hand} to say goodbye"],
        "guide": [
            f"gestures with {hand} to show the way",
            f"points the way with {hand}",
            f"guides someone with a sweep of {hand}",
        ],
        "respond": [f"raises {hand} to answer", f"puts {hand} up in response", f"answers by raising {hand}"],
        "call": [
            "cups both hands around the mouth and calls out",
            "calls out to someone with hands by the mouth",
            "shouts to someone, hands raised to the mouth",
        ],
        "punch": ["throws punches", "punches in front of them", "throws a few punches"],
        "kick": ["kicks", "kicks out with a leg", "throws a few kicks"],
        "slash": [
            "swings a sword with both hands",
            "slashes with a sword held in both hands",
            "cuts the air with a two-handed sword",
        ],
        "dance": ["dances", "dances in place", "does a dance"],
    }
    if content not in phrases:
        raise KeyError(f"no caption phrases for content {content!r}")
    return phrases[content]


def captions_for_take(
    content: str, style: str, side: str | None, rng: np.random.Generator, count: int = 3
) -> list[str]:
    """`count` captions of a take, varied in wording; each names at most one style (none for normal)."""
    style = canonical_style(style)
    verbs = list(content_phrases(content, side))
    rng.shuffle(verbs)
    subjects_plain = ["a person", "someone", "the person", "a man", "a woman"]
    captions: list[str] = []
    for i in range(count):
        verb = verbs[i % len(verbs)]
        if style == "normal":
            subject = subjects_plain[int(rng.integers(len(subjects_plain)))]
            caption = f"{subject} {verb}"
        else:
            subjects, manners = STYLE_PHRASES[style]
            if i % 2 == 0:
                caption = f"{subjects[int(rng.integers(len(subjects)))]} {verb}"
            else:
                subject = subjects_plain[int(rng.integers(3))]
                caption = f"{subject} {verb} {manners[int(rng.integers(len(manners)))]}"
        captions.append(caption + ".")
    return captions


# content -> patterns that name it in a caption (checked in order: the first match names the content)
_CONTENT_PATTERNS: tuple[tuple[str, str], ...] = (
    ("walk-turn-left", r"\bwalk\w*\b.*\b(turn\w*|left turn)\b.*\bleft\b|\bleft turn\b|\bturn\w* (to the )?left\b"),
    ("walk-turn-right", r"\bwalk\w*\b.*\b(turn\w*|right turn)\b.*\bright\b|\bright turn\b|\bturn\w* (to the )?right\b"),
    ("walk-back", r"\b(walk\w*|step\w*) backwards?\b"),
    ("walk-left", r"\bwalk\w*\b.*\b(diagonal\w*|forward and to the|off to the) .*left\b"),
    ("walk-right", r"\bwalk\w*\b.*\b(diagonal\w*|forward and to the|off to the) .*right\b"),
    ("dash", r"\b(sprint\w*|dash\w*)\b"),
    ("run", r"\b(run\w*|ran|jog\w*)\b"),
    ("walk", r"\b(walk\w*|stroll\w*|steps? forward)\b"),
    ("bye", r"\bgoodbye\b|\bbye\b"),
    ("respond", r"\b(answer\w*|respon\w*)\b"),
    ("call", r"\b(call\w* out|shout\w*|calls?)\b"),
    ("guide", r"\b(point\w* the way|show\w* the way|guid\w*|gestur\w*)\b"),
    ("wave", r"\bwav\w*\b"),
    ("raise", r"\b(rais\w*|lift\w*|puts? .* up|hands? up|arms? up)\b"),
    ("bow", r"\bbow\w*\b"),
    ("punch", r"\bpunch\w*\b"),
    ("kick", r"\bkick\w*\b"),
    ("slash", r"\b(sword|slash\w*)\b"),
    ("dance", r"\bdanc\w*\b"),
)
_SIDE = re.compile(r"\b(left|right|both)\b")


def content_of_caption(caption: str) -> str | None:
    """The real-data content a caption names (the first pattern it matches), or None."""
    text = caption.lower()
    for content, pattern in _CONTENT_PATTERNS:
        if re.search(pattern, text):
            return content
    return None


def side_of_caption(caption: str) -> str | None:
    """left, right or both as a caption says of the hands (the first side word), or None."""
    match = _SIDE.search(caption.lower())
    return match.group(1) if match else None
