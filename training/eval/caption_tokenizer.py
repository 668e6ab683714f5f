"""The COCO caption pipeline's tokenisation (pycocoevalcap's PTBTokenizer) and a pure-Python copy of it.

pycocoevalcap's PTBTokenizer writes the captions one a line to a file and runs the Stanford CoreNLP 3.4.1
PTBTokenizer shipped inside pycocoevalcap (`java -cp stanford-corenlp-3.4.1.jar
edu.stanford.nlp.process.PTBTokenizer -preserveLines -lowerCase FILE`), then drops the tokens in its
PUNCTUATIONS list ('' ' `` ` -LRB- -RRB- -LCB- -RCB- . ? ! , : - -- ... ;). What that does to caption text:
    contractions and possessives split off:  doesn't -> does n't, can't -> ca n't, won't -> wo n't,
        I'm -> i 'm, they're -> they 're, man's -> man 's, boys' -> boys (the quote is punctuation)
    hyphenated words, numbers, slashed pairs and acronyms stay whole: counter-clockwise, 2.5, 1,000,
        90-degree, left/right, e.g., u.s.
    brackets become -lrb- -rrb- -lsb- -rsb- -lcb- -rcb-: -lowerCase lowercases them, so PUNCTUATIONS
        (upper-case -LRB- ...) no longer drops them: they stay tokens
    "cannot", "gonna", "wanna", "gotta", "lemme", "gimme" split (can not, gon na, ...)
    quotes become `` '' ` ' (dropped); ! and ? runs longer than one (!!, ?!) stay tokens; so do
        % $ # & * / + = < > and other symbols
    a word's final period stays on a few abbreviations and single letters (etc., mr., e.g., z.); a
        sentence-final period is split off and dropped
    a few runs of numbers read as a phone number become one token with no-break spaces ("90 180 270";
        BLEU and CIDEr split it at them again, ROUGE-L splits at spaces only); so does "1 1/2".

`ptb_tokenize(captions)` runs pycocoevalcap's PTBTokenizer once for the whole batch (one Java start:
about 0.3 s for 500 captions, where a run per caption would take 0.2 s each); each caption is followed
by a line holding only "." so that no caption's last token depends on the caption after it (CoreNLP
looks past the newline: "etc." before a capitalised line becomes "etc." "."; the official pipeline's
own file has no such separator, and its last line, with no newline after it, tokenises "they're" as
"they ` re"). `python_tokenize(text)` reproduces the same tokens without Java: a longest-match
scanner over the CoreNLP 3.4.1 lexer rules that caption text meets (rules and word lists as the jar
was seen to apply them), checked against the jar by tests/training/test_caption_tokenizer.py.
`tokenize_captions` uses the jar where `java` is on PATH and runs, the copy otherwise, and says
which it used.
"""

from __future__ import annotations

import functools
import re
import shutil
import unicodedata
import warnings
from typing import Sequence

PTB = "ptb"
PYTHON = "python-ptb-compatible"

# pycocoevalcap.tokenizer.ptbtokenizer.PUNCTUATIONS (kept here so the copy needs no pycocoevalcap)
PUNCTUATIONS = frozenset(
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--", "...", ";"]
)
# Characters that CoreNLP reads as line ends (they would shift the lines of its output): spaces here.
_LINE_BREAKS = re.compile("[\r\n\u2028\u2029\x0b\x0c\x85]")
_ASTRAL = re.compile("[\U00010000-\U0010ffff]")
_SEPARATOR = "."  # the line after each caption: one period, a dropped token


def java_available() -> bool:
    return shutil.which("java") is not None


# -- the Java pipeline -----------------------------------------------------------------------------
def ptb_tokenize(captions: Sequence[str]) -> list[list[str]]:
    """Tokens of each caption from pycocoevalcap's PTBTokenizer, one Java run for the whole batch.
    Raises RuntimeError when the run does not give back every caption."""
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    lines = [_LINE_BREAKS.sub(" ", caption) for caption in captions]
    if not lines:
        return []
    feed: dict[int, list[dict[str, str]]] = {}
    for index, line in enumerate(lines):
        feed[2 * index] = [{"caption": line}]
        feed[2 * index + 1] = [{"caption": _SEPARATOR}]
    try:
        out = PTBTokenizer().tokenize(feed)
    except OSError as error:  # no java, or pycocoevalcap's folder is read-only (it writes its input there)
        raise RuntimeError(f"PTBTokenizer did not run: {error}") from error
    missing = [index for index in range(len(lines)) if 2 * index not in out or 2 * index + 1 not in out]
    if missing or any(out[2 * index + 1] != [""] for index in range(len(lines))):
        raise RuntimeError(f"PTBTokenizer gave back {len(out)} of {len(feed)} lines (java failed?)")
    # split at spaces only: CoreNLP joins a few tokens with no-break spaces ("1\u00a01/2")
    return [[word for word in out[2 * index][0].split(" ") if word] for index in range(len(lines))]


# -- the pure-Python copy --------------------------------------------------------------------------
def _words(*names: str) -> str:
    """Alternation of words, longest first (Python takes the first alternative that fits): caseless,
    but a capitalised name's first letter only matches a capital (CoreNLP's "[A]rk")."""

    def one(name: str) -> str:
        return f"{name[0]}(?i:{name[1:]})" if name[0].isupper() else f"(?i:{name})"

    return "|".join(one(name) for name in sorted(names, key=len, reverse=True))


_SPACE = "[ \t\u00a0\u2000-\u200a\u3000]"
_NL = "(?:\r\n?|\n|[\u2028\u2029\x0b\x0c\x85])"
_SPACENL = f"(?:{_SPACE}|{_NL})"


def _letter_class() -> str:
    """A character class of the letters of the Basic Multilingual Plane (Java's Character.isLetter:
    Unicode categories L*); Python's [^\\W\\d_] would also take numerals such as ½ and ²."""
    ranges, start = [], None
    for code in range(0x10000 + 1):
        letter = code < 0x10000 and unicodedata.category(chr(code)).startswith("L")
        if letter and start is None:
            start = code
        elif not letter and start is not None:
            ranges.append(re.escape(chr(start)) + ("" if code - 1 == start else "-" + re.escape(chr(code - 1))))
            start = None
    return "[" + "".join(ranges) + "]"


_L = _letter_class()
_LETTER = f"(?:{_L}|\u00ad|&[aeiouAEIOU](?:acute|grave|uml);)"
_ALNUM = f"(?:{_L}|\\d)"
_DIGIT = r"\d"
_APOS = "(?:['\u0092\u2019]|&apos;)"
_APOSETC = f"(?:{_APOS}|[`\u0091\u2018\u201b])"
_WORD = f"{_LETTER}(?:{_LETTER}|{_DIGIT})*(?:[.!?]{_LETTER}(?:{_LETTER}|{_DIGIT})*)*"
_REDAUX = f"{_APOS}(?:(?i:re|ve|ll)|[msdMSD])"
_SWORD = "[A-Za-z\u00ad]*[A-MO-Za-mo-z]\u00ad*"
_SREDAUX = f"[nN]{_APOSETC}[tT]"
_NUM = r"(?:\d*(?:[.:,\u00ad\u066b\u066c]\d+)+|\d+)"
_HYPHEN = "[-_\u058a\u2010\u2011]"
_ACRO = (
    r"(?:[A-Za-z](?:\.[A-Za-z])+|(?i:canada|sino|korean|eu|japan|non)-[Uu]\.[Ss]"
    r"|[Uu]\.[Ss]\.-(?:[Uu]\.[Kk]|[Uu]\.[Ss]\.[Ss]\.[Rr]))"
)
_ACRO1 = r"(?:[A-Za-z](?:\.[A-Za-z])*)"  # one letter counts as an acronym before a sentence-starting word
_SGML_NAME = r"[A-Za-z][A-Za-z0-9_:.\-]*"
_SGML = (
    rf"<(?:[!?][A-Za-z\-][^>\r\n]*|{_SGML_NAME}(?:[ ]+(?:{_SGML_NAME}[ ]*=[ ]*(?:'[^'\r\n]*'|\"[^\"\r\n]*\""
    rf"|{_SGML_NAME})|{_SGML_NAME}))*[ ]*/?|/{_SGML_NAME})[ ]*>"
)
# Abbreviations that keep their period (as CoreNLP 3.4.1 was seen to keep them): caseless, but a
# capitalised entry only with a capital first letter ("Ark." keeps its period, "ark." does not).
# _ABBREV1 ones before a space and a capital or a second space are a sentence end too ("etc." ".").
_ABBREV1 = _words(
    "jan",
    "feb",
    "mar",
    "apr",
    "jun",
    "jul",
    "aug",
    "sep",
    "sept",
    "oct",
    "nov",
    "dec",
    "mon",
    "tue",
    "tues",
    "wed",
    "thu",
    "thurs",
    "fri",
    "ala",
    "ariz",
    "Az",
    "Ark",
    "calif",
    "colo",
    "conn",
    "ct",
    "dak",
    "Del",
    "fla",
    "ga",
    "Ill",
    "ind",
    "kan",
    "kans",
    "ky",
    "La",
    "Mass",
    "md",
    "mich",
    "minn",
    "Miss",
    "mo",
    "mont",
    "neb",
    "nev",
    "okla",
    "Ore",
    "Pa",
    "penn",
    "tenn",
    "Tex",
    "va",
    "vt",
    "Wash",
    "wis",
    "wisc",
    "wyo",
    "inc",
    "co",
    "cos",
    "corp",
    "pty",
    "ptys",
    "ptes",
    "pte",
    "ltd",
    "plc",
    "rt",
    "bancorp",
    "bhd",
    "assn",
    "univ",
    "intl",
    "sys",
    "tel",
    "est",
    "ext",
    "sq",
    "jr",
    "sr",
    "bros",
    r"ed\.d",
    r"ph\.d",
    "blvd",
    "rd",
    "esq",
    "etc",
    "al",
    "seq",
    "bldg",
)
_ABBREV4 = _words(
    "mr",
    "mrs",
    "ms",
    "Miss",
    "dr",
    "drs",
    "prof",
    "profs",
    "sen",
    "sens",
    "rep",
    "reps",
    "atty",
    "attys",
    "lt",
    "col",
    "gen",
    "messrs",
    "gov",
    "govs",
    "adm",
    "rev",
    "maj",
    "sgt",
    "cpl",
    "pvt",
    "capt",
    "st",
    "ste",
    "ave",
    "pres",
    "lieut",
    "hon",
    "brig",
    "cmdr",
    "comdr",
    "pfc",
    "spc",
    "supt",
    "supts",
    "det",
    "mt",
    "ft",
    "adj",
    "adv",
    "asst",
    "assoc",
    "ens",
    "insp",
    "mlle",
    "mme",
    "msgr",
    "sfc",
    "vs",
    "alex",
    "wm",
    "jos",
    "cie",
    r"a\.k\.a",
    "cf",
    "treas",
    "ph",
    "invt",
    "elec",
    "natl",
    "mfg",
    "mtg",
    "dept",
)
_ABBREV3 = _words("ca", "fig", "figs", "prop", "no", "nos", "art", "pp", "op")
# Words that start a sentence after an acronym ("in the U.S. The ..."): capitalised
_SENT_WORDS = _words(
    "About",
    "According",
    "Additionally",
    "After",
    "An",
    "A",
    "As",
    "At",
    "But",
    "Earlier",
    "He",
    "Her",
    "Here",
    "However",
    "If",
    "In",
    "It",
    "Last",
    "Many",
    "More",
    r"Mr\.",
    r"Ms\.",
    "Now",
    "Once",
    "One",
    "Other",
    "Our",
    "She",
    "Since",
    "So",
    "Some",
    "Such",
    "That",
    "The",
    "Their",
    "Then",
    "There",
    "These",
    "They",
    "This",
    "We",
    "When",
    "While",
    "What",
    "Yet",
    "You",
)
_FILENAME_EXT = _words(  # "5.x" is a file name
    "bat",
    "bmp",
    "c",
    "class",
    "cgi",
    "cpp",
    "dll",
    "doc",
    "docx",
    "exe",
    "gif",
    "gz",
    "h",
    "htm",
    "html",
    "jar",
    "java",
    "jpeg",
    "jpg",
    "mov",
    "mp3",
    "pdf",
    "php",
    "pl",
    "png",
    "ppt",
    "ps",
    "py",
    "sql",
    "tar",
    "txt",
    "wav",
    "x",
    "xml",
    "zip",
)
_MISCSYMBOL = (
    "[+%&~^|\\\\\u00a6\u00a7\u00a8\u00a9\u00ac\u00ae\u00af\u00b0-\u00b3\u00b4-\u00ba\u00d7\u00f7\u0387"
    "\u05be\u05c0\u05c3\u05c6\u05f3\u05f4\u0600-\u0603\u0606-\u060a\u060c\u0614\u061b\u061e\u066a\u066d"
    "\u0703-\u070d\u07f6\u07f7\u07f8\u0964\u0965\u0e4f\u1fbd\u2016\u2017\u2020-\u2025\u2030-\u2038\u203b"
    "\u203c\u2043\u203e-\u2042\u2044\u207a-\u207f\u208a-\u208e\u2100-\u214f\u2190-\u21ff\u2200-\u2bff"
    "\u3001-\u3006\u3008-\u3020\u30fb\uff01-\uff0f\uff1a-\uff20\uff3b-\uff40\uff5b-\uff65]"
)
_THING_PART = f"(?:[dDoOlL]{_APOSETC}{_ALNUM})?{_ALNUM}+"
_THING = f"{_THING_PART}(?:{_HYPHEN}{_THING_PART})*"
_HTHING = f"[A-Za-z0-9][A-Za-z0-9.,\u00ad]*(?:-(?:{_ACRO}\\.|[A-Za-z0-9\u00ad]+))+"
_THINGA = r"[A-Z]+(?:(?:[+&]|&amp;)[A-Z]+)+"

# (rule, token pattern, trailing context or None, what the token becomes); in CoreNLP's order, which
# breaks ties between matches of the same length (trailing context counts towards the length).
_KEEP, _DROP = "keep", "drop"
_RULES: list[tuple[str, str | tuple[str, ...], str | None, str]] = [
    ("programming_language", r"(?i:c\+\+|[cf]#)", None, _KEEP),
    ("assimilation3", r"(?i:cannot|'twas)", None, "pushback3"),
    ("assimilation2", r"(?i:'tis|gonna|gotta|lemme|gimme|wanna)", None, "pushback2"),
    ("sgml", _SGML, None, "space"),
    ("mdash", "&(?:MD|mdash|ndash);|[\u0096\u0097\u2013\u2014\u2015]", None, "mdash"),
    ("amp", "&amp;", None, "amp"),
    ("sppunc", r"&(?:HT|TL|UR|LR|QC|QL|QR|odq|cdq|#[0-9]+);", None, _KEEP),
    ("word_redaux", _WORD, _REDAUX, "soft"),
    ("sword_sredaux", _SWORD, _SREDAUX, "soft"),
    ("word", _WORD, None, "soft"),
    (
        "apoword",
        (
            f"{_APOS}[nN]{_APOS}?",
            f"[lLdDjJ]{_APOS}",
            f"(?i:dunkin|somethin|ol){_APOS}",
            f"{_APOS}(?i:em)",
            f"[A-HJ-XZn]{_APOSETC}{_LETTER}{{2}}{_LETTER}*",
            f"{_APOS}[2-9]0[sS]",
            f"{_APOS}(?i:till?)",
            f"{_LETTER}+[aeiouyAEIOUY]{_APOSETC}[aeiouA-Z]{_LETTER}*",
            f"{_APOS}(?i:cause)",
            "(?i:cont'd\\.?)",
            "(?i:'twas|nor'easter|c'mon|e'er|s'mores|ev'ry|li'l|nat'l)",
            f"[oO]{_APOSETC}[oO]",
        ),
        None,
        _KEEP,
    ),
    ("apoword2", f"[yY]{_APOS}", _L, _KEEP),
    ("fullurl", r"(?i:https?)://[^ \t\n\f\r\"<>|()]+[^ \t\n\f\r\"<>|.!?(){},-]", None, _KEEP),
    (
        "likelyurl",
        tuple(
            site + r"(?:/[^ \t\n\f\r\"<>|()]+[^ \t\n\f\r\"<>|.!?(){},-])?"
            for site in (
                r"www\.(?:[^ \t\n\f\r\"<>|.!?(){},]+\.)+[a-zA-Z]{2,4}",
                r"(?:[^ \t\n\f\r\"`'<>|.!?(){},-_$]+\.)+(?i:com|net|org|edu)",
            )
        ),
        None,
        _KEEP,
    ),
    (
        "email",
        '(?:&lt;|<)?[a-zA-Z0-9][^ \t\n\f\r"<>|()\u00a0{}]*@(?:[^ \t\n\f\r"<>|(){}.\u00a0]+\\.)*'
        '[^ \t\n\f\r"<>|(){}.\u00a0]+(?:&gt;|>)?',
        None,
        _KEEP,
    ),
    ("twitter", ("[@\uff20][a-zA-Z_][a-zA-Z_0-9]*", f"[#\uff03]{_LETTER}+"), None, _KEEP),
    ("redaux_before", _REDAUX, "[^A-Za-z]", "quotes_right"),
    ("sredaux", _SREDAUX, None, "quotes_right"),
    ("date", r"\d{1,2}[-/]\d{1,2}[-/]\d{2,4}", None, _KEEP),
    ("number", f"[-+]?{_NUM}", None, "soft"),
    (
        "subsupnum",
        "[\u207a\u207b\u208a\u208b]?(?:[\u2070\u00b9\u00b2\u00b3\u2074-\u2079]+|[\u2080-\u2089]+)",
        None,
        _KEEP,
    ),
    ("frac", "(?:\\d{1,4}[- \u00a0])?\\d{1,4}(?:\\\\?/|\u2044)\\d{1,4}", None, "space"),
    ("frac2", "[\u00bc\u00bd\u00be\u2153-\u215e]", None, "fraction"),
    (
        "tbspec",
        f"(?i:-(?:rrb|lrb|rcb|lcb|rsb|lsb)-|c\\.d\\.s|pro-|anti-|s(?:&|&amp;)p-500|s(?:&|&amp;)ls"
        f"|cap{_APOS}n|c{_APOS}est)",
        None,
        "amp",
    ),
    ("thing3", r"[A-Za-z0-9]+(?:-[A-Za-z]+){0,2}(?:\\?/[A-Za-z0-9]+(?:-[A-Za-z]+){0,2}){1,2}", None, _KEEP),
    ("dolsign", r"[A-Z]*\$|#", None, _KEEP),
    (
        "dolsign2",
        "[\u00a2\u00a3\u00a4\u00a5\u0080\u20a0\u20ac\u060b\u0e3f\u20a4\uffe0\uffe1\uffe5\uffe6]",
        None,
        "currency",
    ),
    ("acronym_sentence", f"{_ACRO1}\\.", f"{_SPACE}+(?:{_SENT_WORDS}){_SPACENL}", "acronym"),
    ("abbrev3", f"(?:{_ABBREV3})\\.", f"{_SPACENL}?\\d", _KEEP),
    ("abbrev1_sentence", f"(?:{_ABBREV1})\\.", f"{_SPACENL}(?:{_SPACENL}|[A-Z]|{_SGML})", "period_too"),
    ("abbrev1", f"(?:{_ABBREV1})\\.", "[\\s\\S]{2}", _KEEP),  # any two characters after it
    ("abbrev2", (f"{_ACRO}\\.", f"(?:{_ABBREV4})\\.", "[A-Za-z]\\."), None, _KEEP),
    ("abbrev4", (_ACRO, f"(?:{_ABBREV4})", "[A-Za-z]"), _SPACE, _KEEP),
    ("acro", _ACRO, _SPACENL, _KEEP),
    ("tbspec2", f"{_APOS}[0-9][0-9]", _SPACENL, _KEEP),
    ("filename", f"{_ALNUM}+(?:\\.{_ALNUM}+)*\\.(?:{_FILENAME_EXT})", f"(?:{_SPACENL}|[.?!,])", _KEEP),
    ("word_period", f"{_WORD}\\.", "[,;:\u3001]", "soft"),
    # phone numbers, and so runs of numbers: "90 180 270" is one token (with no-break spaces)
    (
        "phone",
        (
            "(?:\\([0-9]{2,3}\\)[ \u00a0]?|(?:\\+\\+?)?(?:[0-9]{2,4}[- \u00a0])?[0-9]{2,4}[- \u00a0])"
            "[0-9]{3,4}[- \u00a0]?[0-9]{3,5}",
            r"(?:(?:\+\+?)?[0-9]{2,4}\.)?[0-9]{2,4}\.[0-9]{3,4}\.[0-9]{3,5}",
        ),
        None,
        "phone",
    ),
    ("dblquote_left", '"|&quot;', "[A-Za-z0-9$]", "quotes_left"),
    ("dblquote", '"|&quot;', None, "quotes_right"),
    ("duckfeet", "<<|>>", None, _KEEP),
    ("lessthan", "<|&lt;", None, "<"),
    ("greaterthan", ">|&gt;", None, ">"),
    ("smiley", "[<>]?[:;=][-o*']?[()DPdpO\\\\{@|\\[\\]]", "[^A-Za-z0-9]", "smiley"),
    (
        "asian_smiley",
        ("[-^x=~<>']_[-^x=~<>']", r"\([-^x=~<>'][_.]?[-^x=~<>']\)", r"\([\^x=~<>']-[\^x=~<>'`]\)"),
        None,
        "smiley",
    ),
    ("brace", "[{}\\[\\]()]", None, "bracket"),
    ("hyphens", "-+", None, "hyphens"),
    ("ldots", "\\.{3,5}|(?:\\.[ \u00a0]){2,4}\\.|[\u0085\u2026]", None, "..."),
    ("fnmarks", "@+|#+|_+", None, _KEEP),
    ("asterisks", r"\*+|(?:\\\*){1,3}", None, _KEEP),
    ("insentp", "[,;:\u3001]", None, _KEEP),
    ("bangs", "[?!]+", None, _KEEP),
    ("period", "[.\u00a1\u00bf\u037e\u0589\u061f\u06d4\u0700-\u0702\u07fa]", None, _KEEP),
    ("equals", "=", None, _KEEP),
    ("slash", "/", None, _KEEP),
    ("hthing_period", f"{_HTHING}\\.", "[,;:]", "soft"),
    ("hthing", _HTHING, None, "soft"),
    ("thing_period", f"{_THING}\\.", "[,;:]", _KEEP),
    ("thing", _THING, None, _KEEP),
    ("thinga_period", f"{_THINGA}\\.", "[,;:]", "amp"),
    ("thinga", _THINGA, None, "amp"),
    ("quote_left", "'", "[A-Za-z][^ \t\n\r\u00a0]", "quotes_left"),
    ("redaux", _REDAUX, None, "quotes_right"),
    (
        "quotes",
        (
            _APOS,
            "''",
            "[`\u2018\u2019\u201a\u201b\u201c\u201d\u0091\u0092\u0093\u0094\u201e\u201f\u2039\u203a\u00ab\u00bb]{1,2}",
        ),
        None,
        "quotes_right",
    ),
    ("misc", _MISCSYMBOL, None, _KEEP),
    ("space", f"\x00|{_SPACE}+|[\u200b\u200e\u200f\ufeff]|&nbsp;|{_NL}", None, _DROP),
]


@functools.lru_cache(maxsize=1)
def _compiled() -> list[tuple[str, re.Pattern, str]]:
    rules = []
    for name, tokens, context, action in _RULES:
        # a rule's alternatives apart, so that the longest of them wins (CoreNLP's lexer takes the
        # longest match; Python's alternation takes the first that fits)
        for token in (tokens,) if isinstance(tokens, str) else tokens:
            pattern = f"(?P<t>{token})" + (f"(?P<c>{context})" if context else "")
            rules.append((name, re.compile(pattern), action))
    return rules


_FRACTIONS = {"\u00bc": "1/4", "\u00bd": "1/2", "\u00be": "3/4", "\u2153": "1/3", "\u2154": "2/3"}
_CURRENCY = {"\u00a2": "cents", "\u00a3": "#", "\u0080": "$", "\u00a4": "$", "\u20a0": "$", "\u20ac": "$"}
_BRACKETS = {"(": "-LRB-", ")": "-RRB-", "{": "-LCB-", "}": "-RCB-", "[": "-LSB-", "]": "-RSB-"}
_LEFT_QUOTES = str.maketrans(
    {
        "\u0091": "`",
        "\u2018": "`",
        "\u201b": "`",
        "\u2039": "`",
        "\u0092": "'",
        "\u2019": "'",
        "\u203a": "'",
        "\u0093": "``",
        "\u201c": "``",
        "\u00ab": "``",
        "\u0094": "''",
        "\u201d": "''",
        "\u00bb": "''",
    }
)


def _latex_quotes(text: str, left: bool) -> str:
    text = re.sub("&apos;|'", "`" if left else "'", text)
    text = re.sub('"|&quot;', "``" if left else "''", text)
    return text.translate(_LEFT_QUOTES)


def _tokens_of(text: str) -> list[str]:
    """CoreNLP 3.4.1 PTBLexer tokens (before lowercasing) of one line of text followed by the line
    ptb_tokenize puts after every caption."""
    rules = _compiled()
    text = text + "\n" + _SEPARATOR
    end = len(text) - 1 - len(_SEPARATOR)
    out: list[str] = []
    pos = 0
    while pos < end:
        best = None
        for name, pattern, action in rules:
            match = pattern.match(text, pos)
            if match and match.end() > pos and (best is None or match.end() > best[0].end()):
                best = (match, name, action)
        if best is None:  # untokenizable: CoreNLP deletes it
            pos += 1
            continue
        match, name, action = best
        token = match.group("t")
        pos += len(token)
        if action == _DROP:
            continue
        if action in ("pushback3", "pushback2"):
            cut = len(token) - int(action[-1])
            token = token[:cut]
            pos -= len(match.group("t")) - cut
        elif action == "soft":
            token = token.replace("\u00ad", "")
        elif action == "space":
            token = token.replace(" ", "\u00a0")
        elif action == "mdash":
            token = "--"
        elif action == "amp":
            token = re.sub("(?i:&amp;)", "&", token)
        elif action == "quotes_right":
            token = _latex_quotes(token, left=False)
        elif action == "quotes_left":
            token = _latex_quotes(token, left=True)
        elif action == "fraction":
            token = _FRACTIONS.get(token, token)
        elif action == "currency":
            token = _CURRENCY.get(token, token)
        elif action == "acronym":
            if len(token) == 2:  # "a." before "The": the letter, then the period
                token = token[0]
                pos -= 1
            else:  # "U.S." before "The": the acronym, then a period as well
                out.append(token)
                token = "."
        elif action == "period_too":
            out.append(token)
            token = "."
        elif action == "phone":
            token = token.replace(" ", "\u00a0").replace("(", "-LRB-").replace(")", "-RRB-")
        elif action == "smiley":
            token = token.replace("(", "-LRB-").replace(")", "-RRB-")
        elif action == "bracket":
            token = _BRACKETS[token]
        elif action == "hyphens":
            token = "--" if 3 <= len(token) <= 4 else token
        elif action in ("...", "<", ">"):
            token = action
        out.append(token)
    return out


def python_tokenize(text: str) -> list[str]:
    """The tokens `ptb_tokenize` gives `text`, without Java: CoreNLP's tokens, lowercased, less
    pycocoevalcap's PUNCTUATIONS."""
    line = _LINE_BREAKS.sub(" ", text)
    # CoreNLP reads UTF-16: a character outside the Basic Multilingual Plane (an emoji) is two
    # surrogates it cannot tokenise and deletes; NULs are what the scanner here deletes alike
    line = _ASTRAL.sub("\x00\x00", line)
    return [word for word in (token.lower() for token in _tokens_of(line)) if word not in PUNCTUATIONS]


def tokenize_captions(captions: Sequence[str], tokenizer: str | None = None) -> tuple[list[list[str]], str]:
    """(tokens of each caption, which tokeniser gave them: PTB or PYTHON). `tokenizer` None: PTB where
    `java` is on PATH and the run succeeds (with a warning when it does not), PYTHON otherwise."""
    if tokenizer not in (None, PTB, PYTHON):
        raise ValueError(f"tokenizer must be {PTB!r} or {PYTHON!r}; got {tokenizer!r}")
    if tokenizer == PTB or (tokenizer is None and java_available()):
        try:
            return ptb_tokenize(captions), PTB
        except RuntimeError as error:
            if tokenizer == PTB:
                raise
            warnings.warn(f"{error}; tokenising the captions with the pure-Python copy", RuntimeWarning)
    return [python_tokenize(caption) for caption in captions], PYTHON
