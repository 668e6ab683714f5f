"""English captions of corpus motions, generated from their action parameters.

Each motion gets several distinct captions, varied the way human annotators of HumanML3D vary
theirs: the subject ("a person", "someone", "the man", "a woman", "a figure", ...), synonyms
("walks"/"strolls", "jumps"/"hops"), word order ("after jumping twice, the man ..."), left/right
phrasing ("with his left hand", "using the left arm"), counts as words or digits, and the
connectives of a sequence ("then", "and then", "after that", "before", "after").

Truth by construction: a phrase only names a side, a direction, a count or an angle that the
action's parameters state; where a parameter is not safely visible in the motion (a wave's number
of swings, how long a pose is held, the speed of a jog) the phrase leaves it out or uses a
qualitative word the parameter guarantees ("slowly" only for speed "slow"). The caption checkers
(`training.eval.caption_checks`) parse these captions back and measure them on the motion.

Vocabulary notes: rotations are written "clockwise" and "counter-clockwise" only, so that
`mirror_caption` (which mirrors a caption for a left-right mirrored motion) is an involution.
"""

from __future__ import annotations

import re
from typing import Callable

import numpy as np

from training.corpus.actions import Action, Sequence

# Verb lemma -> (third person singular, present participle).
VERB_FORMS: dict[str, tuple[str, str]] = {
    "walk": ("walks", "walking"),
    "stroll": ("strolls", "strolling"),
    "jog": ("jogs", "jogging"),
    "run": ("runs", "running"),
    "sprint": ("sprints", "sprinting"),
    "step": ("steps", "stepping"),
    "sidestep": ("sidesteps", "sidestepping"),
    "take": ("takes", "taking"),
    "move": ("moves", "moving"),
    "turn": ("turns", "turning"),
    "rotate": ("rotates", "rotating"),
    "make": ("makes", "making"),
    "jump": ("jumps", "jumping"),
    "hop": ("hops", "hopping"),
    "leap": ("leaps", "leaping"),
    "wave": ("waves", "waving"),
    "raise": ("raises", "raising"),
    "lift": ("lifts", "lifting"),
    "lower": ("lowers", "lowering"),
    "put": ("puts", "putting"),
    "hold": ("holds", "holding"),
    "clap": ("claps", "clapping"),
    "punch": ("punches", "punching"),
    "throw": ("throws", "throwing"),
    "jab": ("jabs", "jabbing"),
    "kick": ("kicks", "kicking"),
    "squat": ("squats", "squatting"),
    "crouch": ("crouches", "crouching"),
    "stand": ("stands", "standing"),
    "get": ("gets", "getting"),
    "sit": ("sits", "sitting"),
    "bow": ("bows", "bowing"),
    "give": ("gives", "giving"),
    "look": ("looks", "looking"),
    "glance": ("glances", "glancing"),
    "stretch": ("stretches", "stretching"),
    "remain": ("remains", "remaining"),
    "stay": ("stays", "staying"),
    "wait": ("waits", "waiting"),
    "do": ("does", "doing"),
    "circle": ("circles", "circling"),
    "bend": ("bends", "bending"),
}

# Subjects with the possessive pronoun each takes; a neutral subject takes "his" or "their"
# (both are common in HumanML3D) at random.
SUBJECTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("a person", ("his", "their")),
    ("someone", ("his", "their")),
    ("the person", ("his", "their")),
    ("a man", ("his",)),
    ("the man", ("his",)),
    ("a woman", ("her",)),
    ("the woman", ("her",)),
    ("a figure", ("his", "their")),
    ("somebody", ("his", "their")),
    ("a human", ("his", "their")),
)

NUMBER_WORDS = (
    "zero",
    "one",
    "two",
    "three",
    "four",
    "five",
    "six",
    "seven",
    "eight",
    "nine",
    "ten",
    "eleven",
    "twelve",
)

# A phrase template: verbs in angle brackets take the clause's verb form; {pos} is the
# possessive pronoun; {times} a count phrase.
Templates = list[str]


def _number(n: int, rng: np.random.Generator) -> str:
    return str(n) if rng.random() < 0.35 else NUMBER_WORDS[n]


def _times(n: int, rng: np.random.Generator) -> str:
    if n == 1:
        return "once" if rng.random() < 0.8 else "one time"
    if n == 2 and rng.random() < 0.6:
        return "twice"
    return f"{_number(n, rng)} times"


def _pick(options, rng: np.random.Generator):
    return options[int(rng.integers(len(options)))]


# --- one phrase list per family ---------------------------------------------------------------


def _stand(p: dict, rng) -> Templates:
    phrases = [
        "<stand> still",
        "<stand> in place",
        "<stand> idle",
        "<remain> standing still",
        "<stay> still",
        "<stand> there quietly",
        "<wait> in place",
    ]
    if p["duration"] >= 3.0:
        phrases += ["<stand> still for a while", "<stand> in place for a few seconds"]
    return phrases


_SPEED = {
    "walk": {
        "slow": ["slowly", "at a slow pace"],
        "normal": ["", "at a normal pace", "steadily"],
        "fast": ["quickly", "briskly", "fast"],
    },
    "jog": {"slow": ["slowly", "at an easy pace"], "normal": [""], "fast": ["quickly", "fast"]},
    "run": {"slow": ["at a moderate pace"], "normal": [""], "fast": ["quickly", "fast", "at full speed"]},
}
_GAIT_VERBS = {"walk": ["<walk>"], "jog": ["<jog>"], "run": ["<run>"]}


def _direction_phrases(direction: str) -> list[str]:
    return {
        "forward": ["forward", "forwards", "ahead", "straight ahead", "straight forward"],
        "backward": ["backward", "backwards"],
        "left": ["sideways to the left", "to the left sideways", "sideways to {pos} left"],
        "right": ["sideways to the right", "to the right sideways", "sideways to {pos} right"],
        "clockwise": [
            "in a clockwise circle",
            "in a circle clockwise",
            "clockwise in a full circle",
            "around in a clockwise circle",
        ],
        "counterclockwise": [
            "in a counter-clockwise circle",
            "in a circle counter-clockwise",
            "counter-clockwise in a full circle",
            "around in a counter-clockwise circle",
        ],
    }[direction]


def _locomotion(family: str) -> Callable[[dict, np.random.Generator], Templates]:
    def phrases(p: dict, rng) -> Templates:
        direction, steps, speed = p["direction"], p["steps"], p["speed"]
        verbs = list(_GAIT_VERBS[family])
        if family == "walk" and speed == "slow":
            verbs.append("<stroll>")
        if family == "run" and speed == "fast" and direction == "forward":
            verbs.append("<sprint>")
        out = []
        for _ in range(6):
            verb = _pick(verbs, rng)
            where = _pick(_direction_phrases(direction), rng)
            how = _pick(_SPEED[family][speed], rng)
            out.append(" ".join(x for x in (verb, where, how) if x))
            out.append(" ".join(x for x in (verb, how, where) if x))
        n = _number(steps, rng)
        if direction in ("clockwise", "counterclockwise"):
            out.append(f"<{family}> around in a circle")
        if family == "walk":
            where = _pick(_direction_phrases(direction), rng)
            out += [f"<take> {n} steps {where}", f"<walk> {n} steps {where}"]
            if direction in ("left", "right"):
                out += [f"<sidestep> to the {direction} {n} times", f"<take> {n} steps sideways to the {direction}"]
            if direction == "backward":
                out.append(f"<take> {n} steps backward")
        else:
            out.append(f"<{family}> {_pick(_direction_phrases(direction), rng)} for {n} steps")
        return out

    return phrases


def _turn(p: dict, rng) -> Templates:
    side, angle = p["direction"], p["angle"]
    out = [f"<turn> {side}", f"<turn> to the {side}", f"<turn> to {{pos}} {side}"]
    if angle == 90:
        out += [
            f"<turn> 90 degrees to the {side}",
            f"<turn> ninety degrees {side}",
            f"<make> a quarter turn to the {side}",
            f"<rotate> 90 degrees to the {side}",
        ]
    else:
        out += [
            "<turn> around",
            f"<turn> around to the {side}",
            f"<turn> 180 degrees to the {side}",
            f"<make> a half turn to the {side}",
            "<turn> to face the opposite direction",
            f"<turn> around over {{pos}} {side} shoulder",
        ]
    return out


def _jump(p: dict, rng) -> Templates:
    n, direction = p["count"], p["direction"]
    t = lambda: _times(n, rng)  # noqa: E731 - a fresh count phrase per template
    if direction == "forward":
        out = [
            f"<jump> forward {t()}",
            f"<hop> forward {t()}",
            f"<leap> forward {t()}",
            f"<jump> {t()} forward",
            f"<jump> ahead {t()}",
        ]
        if n > 1:
            out.append(f"<make> {_number(n, rng)} jumps forward")
        else:
            out += ["<make> a single jump forward", "<jump> forward"]
    else:
        out = [
            f"<jump> in place {t()}",
            f"<jump> up and down {t()}",
            f"<hop> on the spot {t()}",
            f"<jump> {t()}",
            f"<jump> {t()} in place",
            f"<hop> {t()} without moving",
        ]
        if n > 1:
            out.append(f"<make> {_number(n, rng)} jumps in place")
        else:
            out += ["<jump> once in place", "<make> a single jump on the spot"]
    return out


def _hand(side: str, rng) -> str:
    return _pick(
        [
            f"with {{pos}} {side} hand",
            f"with the {side} hand",
            f"using the {side} arm",
            f"using {{pos}} {side} hand",
            f"with {{pos}} {side} arm",
        ],
        rng,
    )


def _wave(p: dict, rng) -> Templates:
    side = p["side"]
    if side == "both":
        return [
            "<wave> with both hands",
            "<wave> both arms",
            "<wave> both hands above {pos} head",
            "<wave> with both arms",
            "<wave> using both hands",
        ]
    return [
        f"<wave> {_hand(side, rng)}",
        f"<wave> {_hand(side, rng)}",
        f"<wave> {{pos}} {side} hand",
        f"<wave> hello {_hand(side, rng)}",
        f"<wave> {{pos}} {side} arm",
    ]


def _raise(p: dict, rng) -> Templates:
    side = p["side"]
    if side == "both":
        out = [
            "<raise> both arms",
            "<raise> both hands",
            "<lift> both arms up",
            "<raise> {pos} arms",
            "<raise> both arms and <lower> them again",
            "<put> both hands up",
        ]
    else:
        out = [
            f"<raise> {{pos}} {side} arm",
            f"<raise> the {side} hand",
            f"<lift> {{pos}} {side} arm up",
            f"<raise> {{pos}} {side} hand and <lower> it again",
            f"<lift> the {side} arm",
            f"<raise> {{pos}} {side} arm up",
        ]
    if p["hold"] >= 2.0:
        out.append(f"<hold> {'both arms' if side == 'both' else '{pos} ' + side + ' arm'} up for a while")
    return out


def _clap(p: dict, rng) -> Templates:
    n = p["count"]
    out = [f"<clap> {_times(n, rng)}", f"<clap> {{pos}} hands {_times(n, rng)}", f"<clap> {_times(n, rng)}"]
    if n > 1:
        out += [f"<give> {_number(n, rng)} claps", f"<clap> {{pos}} hands together {_times(n, rng)}"]
    else:
        out += ["<clap> {pos} hands once", "<give> a single clap"]
    return out


def _punch(p: dict, rng) -> Templates:
    side, n = p["side"], p["count"]
    out = [
        f"<punch> {_hand(side, rng)} {_times(n, rng)}",
        f"<punch> {_times(n, rng)} {_hand(side, rng)}",
        f"<punch> forward {_hand(side, rng)} {_times(n, rng)}",
    ]
    if n > 1:
        out += [f"<throw> {_number(n, rng)} punches {_hand(side, rng)}", f"<throw> {_number(n, rng)} {side} punches"]
    else:
        out += [f"<throw> a punch {_hand(side, rng)}", f"<throw> a single {side} punch", f"<punch> {_hand(side, rng)}"]
    return out


def _kick(p: dict, rng) -> Templates:
    side, n = p["side"], p["count"]

    def leg():
        return _pick(
            [f"with {{pos}} {side} leg", f"with the {side} foot", f"using the {side} leg", f"with {{pos}} {side} foot"],
            rng,
        )

    out = [
        f"<kick> {leg()} {_times(n, rng)}",
        f"<kick> {_times(n, rng)} {leg()}",
        f"<kick> forward {leg()} {_times(n, rng)}",
    ]
    if n == 1:
        out += [f"<kick> {leg()}", f"<kick> {{pos}} {side} leg forward", f"<do> a single kick {leg()}"]
    else:
        out += [f"<do> {_number(n, rng)} kicks {leg()}"]
    return out


def _squat(p: dict, rng) -> Templates:
    n, style = p["count"], p["style"]
    verb = "<squat>" if style == "squat" else "<crouch>"
    up = _pick(["<stand> back up", "<stand> up again", "<get> back up", "<stand> up"], rng)
    if n == 1:
        out = [f"{verb} down and {up}", f"{verb} down once and {up}", f"{verb} down and then {up}", f"{verb} and {up}"]
    else:
        out = [f"{verb} down and up {_times(n, rng)}", f"{verb} {_times(n, rng)}", f"{verb} down {_times(n, rng)}"]
        if style == "squat":
            out.append(f"<do> {_number(n, rng)} squats")
    return out


def _sit(p: dict, rng) -> Templates:
    up = lambda: _pick(["<stand> back up", "<get> up again", "<stand> up again", "<get> back up"], rng)  # noqa: E731
    return [
        f"<sit> down on the floor and {up()}",
        f"<sit> down on the ground and then {up()}",
        f"<sit> on the floor for a moment and {up()}",
        f"<sit> down on the floor and {up()}",
    ]


def _bow(p: dict, rng) -> Templates:
    n, depth = p["count"], p["depth"]
    how = ["slightly", "a little", "politely"] if depth == "slight" else ["deeply", "low", "deeply forward"]
    out = []
    for _ in range(3):
        if n == 1:
            out.append(f"<bow> {_pick(how, rng)}")
        else:
            out.append(f"<bow> {_pick(how, rng)} {_times(n, rng)}")
            out.append(f"<bow> {_times(n, rng)}")
    out.append(
        "<give> a slight bow"
        if depth == "slight" and n == 1
        else "<take> a deep bow"
        if n == 1
        else f"<bow> {_times(n, rng)}"
    )
    if n == 1:
        out.append("<bow>")
    return out


def _look_around(p: dict, rng) -> Templates:
    first = p["first"]
    second = "right" if first == "left" else "left"
    return [
        "<look> around",
        f"<look> to the {first} and then to the {second}",
        f"<look> {first} and {second}",
        f"<turn> {{pos}} head to the {first} and then to the {second}",
        "<glance> around",
        f"<look> over to the {first} and then to the {second}",
    ]


def _stretch(p: dict, rng) -> Templates:
    return [
        "<stretch> {pos} arms overhead",
        "<stretch> both arms up above {pos} head",
        "<stretch> upward",
        "<stretch> {pos} arms up over {pos} head",
        "<stretch>",
    ]


FAMILY_PHRASES: dict[str, Callable[[dict, np.random.Generator], Templates]] = {
    "stand": _stand,
    "walk": _locomotion("walk"),
    "jog": _locomotion("jog"),
    "run": _locomotion("run"),
    "turn": _turn,
    "jump": _jump,
    "wave": _wave,
    "raise_arms": _raise,
    "clap": _clap,
    "punch": _punch,
    "kick": _kick,
    "squat": _squat,
    "sit": _sit,
    "bow": _bow,
    "look_around": _look_around,
    "stretch": _stretch,
}


def _conjugate(template: str, form: int, pos: str) -> str:
    """Fill a template: form 0 = third person singular, 1 = present participle."""

    def verb(m: re.Match) -> str:
        lemma = m.group(1)
        if lemma not in VERB_FORMS:
            raise KeyError(f"caption template uses unknown verb <{lemma}>")
        return VERB_FORMS[lemma][form]

    return re.sub(r"\s+", " ", re.sub(r"<(\w+)>", verb, template).replace("{pos}", pos)).strip()


def action_phrases(action: Action, rng: np.random.Generator) -> Templates:
    """The templates that describe one action truly (verbs still in <lemma> form)."""
    if action.family not in FAMILY_PHRASES:
        raise ValueError(f"no captions for action family {action.family!r}")
    return FAMILY_PHRASES[action.family](dict(action.params), rng)


# How often each subject opens a caption: "a person" dominates, as in HumanML3D.
SUBJECT_WEIGHTS = np.array([0.35, 0.15, 0.10, 0.10, 0.08, 0.08, 0.04, 0.04, 0.03, 0.03])


def _sentence(sequence: Sequence, rng: np.random.Generator) -> str:
    subject, pronouns = SUBJECTS[int(rng.choice(len(SUBJECTS), p=SUBJECT_WEIGHTS / SUBJECT_WEIGHTS.sum()))]
    pos = _pick(pronouns, rng)
    templates = [_pick(action_phrases(a, rng), rng) for a in sequence.actions]
    finite = [_conjugate(t, 0, pos) for t in templates]
    gerund = [_conjugate(t, 1, pos) for t in templates]
    n = len(templates)
    if n == 1:
        forms = [f"{subject} {finite[0]}", f"{subject} {finite[0]}", f"{subject} is {gerund[0]}"]
    elif n == 2:
        pronoun = (
            {"his": "he", "her": "she"}.get(pos) if subject in ("a man", "the man", "a woman", "the woman") else None
        )
        later = pronoun or ("the person" if subject != "the person" else "they")
        after_that = f"{subject} {finite[0]}. after that, {later} {finite[1]}" if later != "they" else None
        forms = [
            f"{subject} {finite[0]}, then {finite[1]}",
            f"{subject} {finite[0]} and then {finite[1]}",
            f"{subject} first {finite[0]}, then {finite[1]}",
            f"{subject} {finite[0]} before {gerund[1]}",
            f"after {gerund[0]}, {subject} {finite[1]}",
            f"{subject} {finite[1]} after {gerund[0]}",
            f"{subject} {finite[0]} and {finite[1]}",
        ]
        if after_that:
            forms.append(after_that)
    else:
        forms = [
            f"{subject} {finite[0]}, then {finite[1]}, and then {finite[2]}",
            f"{subject} {finite[0]}, {finite[1]}, and finally {finite[2]}",
            f"{subject} first {finite[0]}, then {finite[1]} and then {finite[2]}",
            f"after {gerund[0]}, {subject} {finite[1]} and then {finite[2]}",
            f"{subject} {finite[0]} and {finite[1]} before {gerund[2]}",
        ]
    text = _pick(forms, rng)
    return text + "."


def captions_for(sequence: Sequence, rng: np.random.Generator, count: int | None = None) -> list[str]:
    """Distinct captions of `sequence` (lower case, ending with a period): `count` of them, or
    3 to 5 chosen by `rng`. Deterministic for the generator's state."""
    wanted = count if count is not None else int(rng.integers(3, 6))
    if wanted < 1:
        raise ValueError(f"count must be at least 1, got {wanted}")
    found: list[str] = []
    for _ in range(60 * wanted):
        text = _sentence(sequence, rng)
        if text not in found:
            found.append(text)
            if len(found) == wanted:
                return found
    raise ValueError(f"could not make {wanted} distinct captions for {sequence.families}")


# --- mirroring -----------------------------------------------------------------------------------

_MIRROR_WORDS = {
    "left": "right",
    "right": "left",
    "leftward": "rightward",
    "rightward": "leftward",
    "leftwards": "rightwards",
    "rightwards": "leftwards",
    "clockwise": "counter-clockwise",
    "counter-clockwise": "clockwise",
}
_MIRROR_RE = re.compile(
    r"(?<![\w-])(counter-clockwise|clockwise|leftwards|rightwards|leftward|rightward|left|right)(?![\w])", re.IGNORECASE
)


def mirror_caption(text: str) -> str:
    """The caption of the left-right mirrored motion: left <-> right, clockwise <->
    counter-clockwise, keeping capitals. An involution on the generator's vocabulary."""

    def swap(m: re.Match) -> str:
        word = m.group(0)
        out = _MIRROR_WORDS[word.lower()]
        if word.isupper():
            return out.upper()
        if word[0].isupper():
            return out[0].upper() + out[1:]
        return out

    return _MIRROR_RE.sub(swap, text)


_MIRROR_VALUES = {"left": "right", "right": "left", "clockwise": "counterclockwise", "counterclockwise": "clockwise"}
_SIDED_PARAMS = ("direction", "side", "first")


def mirror_action(action: Action) -> Action:
    """The action of the left-right mirrored motion (sides, sideways directions and rotations swap)."""
    params = dict(action.params)
    for name in _SIDED_PARAMS:
        if name in params and params[name] in _MIRROR_VALUES:
            params[name] = _MIRROR_VALUES[params[name]]
    return Action(action.family, params)


def mirror_sequence(sequence: Sequence) -> Sequence:
    return Sequence(tuple(mirror_action(a) for a in sequence.actions))


# --- tokens with part-of-speech tags (the middle field of a HumanML3D text line) -----------------
#
# HumanML3D tags its tokens with spaCy. We have no tagger here and need none: captions come from
# the templates above, so a closed-class word list plus the verb table tags every word the
# generator writes (anything else is tagged NOUN). Verbs and plural nouns are lemmatised, as in
# HumanML3D ("walks" -> "walk/VERB", "hands" -> "hand/NOUN").

_CLOSED_CLASS: dict[str, str] = {
    **{w: "DET" for w in ("a", "an", "the", "both", "each", "every", "this", "that")},
    **{
        w: "PRON"
        for w in (
            "his",
            "her",
            "their",
            "he",
            "she",
            "they",
            "it",
            "them",
            "someone",
            "somebody",
            "himself",
            "herself",
            "themselves",
        )
    },
    **{
        w: "ADP"
        for w in (
            "to",
            "with",
            "in",
            "on",
            "for",
            "of",
            "at",
            "over",
            "above",
            "from",
            "into",
            "onto",
            "by",
            "without",
            "through",
            "using",
        )
    },
    **{
        w: "ADV"
        for w in (
            "up",
            "down",
            "forward",
            "forwards",
            "backward",
            "backwards",
            "back",
            "ahead",
            "sideways",
            "slowly",
            "quickly",
            "fast",
            "briskly",
            "steadily",
            "again",
            "still",
            "once",
            "twice",
            "then",
            "first",
            "finally",
            "around",
            "together",
            "there",
            "quietly",
            "deeply",
            "slightly",
            "politely",
            "low",
            "straight",
            "clockwise",
            "counter-clockwise",
            "overhead",
            "upward",
            "idle",
            "after",
            "afterwards",
            "a little",
            "politely",
            "away",
            "while",
        )
    },
    **{w: "CCONJ" for w in ("and", "or", "but")},
    **{w: "SCONJ" for w in ("before",)},
    **{
        w: "ADJ"
        for w in (
            "left",
            "right",
            "slow",
            "normal",
            "full",
            "single",
            "deep",
            "slight",
            "quarter",
            "half",
            "opposite",
            "moderate",
            "easy",
            "few",
            "circular",
        )
    },
    **{w: "NUM" for w in NUMBER_WORDS},
    "is": "AUX",
    "hello": "INTJ",
}
_LEMMAS = {
    "is": "be",
    "steps": "step",
    "times": "time",
    "hands": "hand",
    "arms": "arm",
    "legs": "leg",
    "jumps": "jump",
    "claps": "clap",
    "punches": "punch",
    "kicks": "kick",
    "squats": "squat",
    "degrees": "degree",
    "seconds": "second",
    "feet": "foot",
}
# After these words a verb form is a noun: "a jump", "two steps", "a slight bow".
_NOUN_CONTEXT = {"a", "the", "single", "slight", "deep", "quarter", "half", "right", "left", *NUMBER_WORDS}
_VERB_LEMMAS = {form: lemma for lemma, forms in VERB_FORMS.items() for form in (lemma, *forms)}


def pos_tokens(caption: str) -> list[str]:
    """Lower-cased 'lemma/POS' tokens of a caption, punctuation dropped."""
    words = re.findall(r"[a-z0-9]+(?:[-'][a-z0-9]+)*", caption.lower())
    tokens = []
    for i, word in enumerate(words):
        if word.isdigit():
            tag, lemma = "NUM", word
        elif word in _CLOSED_CLASS:
            tag, lemma = _CLOSED_CLASS[word], _LEMMAS.get(word, word)
        elif word in _VERB_LEMMAS and not (i > 0 and (words[i - 1].isdigit() or words[i - 1] in _NOUN_CONTEXT)):
            tag, lemma = "VERB", _VERB_LEMMAS[word]
        else:
            tag, lemma = "NOUN", _LEMMAS.get(word, word)
        tokens.append(f"{lemma}/{tag}")
    return tokens
