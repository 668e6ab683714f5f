"""The counts a prompt asks for, and which kinematic counter (backend.motion.counting) checks each.

    parse_counts("a person jumps twice, then kicks once with the left leg")
    -> [CountRequest("jump", 2, None, ...), CountRequest("kick", 1, "left", ...)]
    parse_count("a person claps three times") -> CountRequest("clap", 3, None, ...)

A count is "once", "twice", "thrice", "<N> time(s)" (N a numeral or a number word, "one time"
included), or a number before the action's noun ("three jumps", "2 kicks", "a single clap", "a high kick"). It
belongs to the action of its clause (clauses split at commas, semicolons, "then" and "and"), and a
kick's side is the leg its clause names ("with the left leg", "left foot", "kicks left"). Actions the
counters know: jump (also hop), clap, kick. A clause with a count but no such action ("waves three
times") gives no request: nothing here can check it (`has_count` still says it has a count).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from backend.models.numerals import extract_counts, number_value

_VERBS = {
    "jump": r"jump(?:s|ed|ing)?|hop(?:s|ped|ping)?",
    "clap": r"clap(?:s|ped|ping)?",
    "kick": r"kick(?:s|ed|ing)?",
}
_NOUNS = {"jump": r"jumps?|hops?", "clap": r"claps?", "kick": r"kicks?"}
_UNIT_WORDS = (
    "zero|one|two|three|four|five|six|seven|eight|nine|ten|eleven|twelve|thirteen|fourteen|fifteen|"
    "sixteen|seventeen|eighteen|nineteen"
)
_TEN_WORDS = "twenty|thirty|forty|fifty|sixty|seventy|eighty|ninety"
_NUMBER = rf"(?:\d+|(?:{_TEN_WORDS})(?:[- ](?:{_UNIT_WORDS}))?|{_UNIT_WORDS})"
_ADJECTIVES = "single|high|big|small|quick|little|low|front|side|long|short|powerful|strong|hard|light|loud"
_ADVERBS = {"once": 1, "twice": 2, "thrice": 3}
_TIMES = re.compile(rf"\b(?:(?P<adverb>once|twice|thrice)|(?P<number>{_NUMBER})\s+times?)\b", re.IGNORECASE)
# "and" joins clauses except in "up and down", "back and forth", "over and over", "again and again"
_CLAUSES = re.compile(
    r"\s*(?:[,;.]|\bthen\b|(?<!\bup )(?<!\bback )(?<!\bover )(?<!\bagain )\band\b|\bafter that\b|"
    r"\bafterwards\b)\s*",
    re.IGNORECASE,
)
_SIDE = re.compile(r"\b(left|right)\b", re.IGNORECASE)


@dataclass(frozen=True)
class CountRequest:
    action: str  # "jump" | "clap" | "kick": the counter in backend.motion.counting that checks it
    count: int
    side: str | None  # kicks: "left" or "right" (the kicking leg), None when the prompt names none
    clause: str  # the words it was read from


def split_clauses(prompt: str) -> list[str]:
    """The prompt's clauses, split at commas, semicolons, full stops, "then", "and", "after that"."""
    return [part.strip() for part in _CLAUSES.split(prompt) if part and part.strip()]


def _count_in(clause: str, action: str) -> int | None:
    """The count of `action` in one clause, or None."""
    times = _TIMES.search(clause)
    if times:
        if times.group("adverb"):
            return _ADVERBS[times.group("adverb").lower()]
        return int(number_value(times.group("number")))
    noun = re.search(rf"\b(?P<number>{_NUMBER})\s+(?:\w+\s+)?(?:{_NOUNS[action]})\b", clause, re.IGNORECASE)
    if noun:
        return int(number_value(noun.group("number")))
    # "a" only before the noun or a describing word: in "a person jumps" the noun is the verb
    if re.search(rf"\ban?\s+(?:(?:{_ADJECTIVES})\s+)?(?:{_NOUNS[action]})\b", clause, re.IGNORECASE):
        return 1
    return None


def parse_counts(prompt: str) -> list[CountRequest]:
    """Every counted action of the prompt that a counter can check, in the prompt's order."""
    if not isinstance(prompt, str):
        raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
    requests = []
    for clause in split_clauses(prompt):
        for action, verbs in _VERBS.items():
            if not re.search(rf"\b(?:{verbs})\b", clause, re.IGNORECASE):
                continue
            count = _count_in(clause, action)
            if count is None:
                continue
            side = None
            if action == "kick":
                found = _SIDE.search(clause)
                side = found.group(1).lower() if found else None
            requests.append(CountRequest(action, count, side, clause))
            break  # one action per clause: "jumps and claps twice" is split at "and" already
    return requests


def parse_count(prompt: str) -> CountRequest | None:
    """The prompt's one counted action, or None when it has none; ValueError when it has several
    (a motion of several counted actions is checked clause by clause, with `parse_counts`)."""
    requests = parse_counts(prompt)
    if len(requests) > 1:
        clauses = ", ".join(r.clause for r in requests)
        raise ValueError(f"the prompt asks for {len(requests)} counted actions ({clauses}); use parse_counts")
    return requests[0] if requests else None


def has_count(prompt: str) -> bool:
    """Whether the prompt asks for any count at all (counted or not by a counter here): "once",
    "twice", "three times", "four steps", "90 degrees" (backend.models.numerals' rule)."""
    return bool(extract_counts(prompt).counts) or bool(parse_counts(prompt))
