"""The caption metrics tokenise like the COCO pipeline (pycocoevalcap's PTBTokenizer: Stanford CoreNLP
through Java): the pure-Python copy gives PTBTokenizer's tokens on every caption of
fixtures/caption_tokenizer_captions.txt (corpus-style and human-style captions with contractions,
possessives, hyphens, numbers, quotes, brackets and punctuation), and BLEU@1/@4, ROUGE-L and CIDEr as
corpus_scores computes them equal the official pipeline's (PTBTokenizer, then Bleu(4), Rouge(), Cider()
compute_score). The comparisons with Java skip where `java` is not installed; tokens PTBTokenizer was
seen to give are checked without it."""

from __future__ import annotations

import contextlib
import io
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from training.eval import caption_tokenizer
from training.eval.caption_tokenizer import PTB, PYTHON, ptb_tokenize, python_tokenize, tokenize_captions

FIXTURE = Path(__file__).parent / "fixtures" / "caption_tokenizer_captions.txt"
needs_java = pytest.mark.skipif(shutil.which("java") is None, reason="PTBTokenizer needs java")

# PTBTokenizer's output (stanford-corenlp-3.4.1, -preserveLines -lowerCase, PUNCTUATIONS dropped)
KNOWN = {
    "a person walks counter-clockwise in a circle.": "a person walks counter-clockwise in a circle",
    "the man's left hand waves 2.5 times": "the man 's left hand waves 2.5 times",
    "someone doesn't stop: they jump, then kick!": "someone does n't stop they jump then kick",
    "I can't, won't; I'm sure they're here.": "i ca n't wo n't i 'm sure they 're here",
    "a person takes 1,000 steps (or so it seems).": "a person takes 1,000 steps -lrb- or so it seems -rrb-",
    "a person [slowly] walks {quickly}.": "a person -lsb- slowly -rsb- walks -lcb- quickly -rcb-",
    'the person says "hello" and waves.': "the person says hello and waves",
    "the boys' hands clap; James' too.": "the boys hands clap james too",
    "a person steps left/right, e.g. twice, etc.": "a person steps left/right e.g. twice etc.",
    "the person cannot stand still -- gonna jump!!": "the person can not stand still gon na jump !!",
    "a person walks... then stops?!": "a person walks then stops ?!",
    "The figure walks to the U.S. The end.": "the figure walks to the u.s. the end",
    "someone turns 90°, then 1 1/2 times.": "someone turns 90 ° then 1\u00a01/2 times",
    "a man walks forward.He then turns.": "a man walks forward.he then turns",
    "a woman waves “goodbye” — twice.": "a woman waves goodbye twice",
    "the man’s arm doesn’t move.": "the man 's arm does n't move",
    "   ": "",
}


def fixture_captions() -> list[str]:
    lines = FIXTURE.read_text(encoding="utf-8").splitlines()
    return [line for line in lines if line.strip() and not line.startswith("#")]


def test_the_fixture_holds_the_cases():
    captions = fixture_captions()
    assert len(captions) >= 200
    text = "\n".join(captions)
    for piece in (
        "n't",
        "'s",
        "'re",
        "'m",
        "counter-clockwise",
        "2.5",
        "1,000",
        "(",
        "[",
        '"',
        "“",
        "...",
        "--",
        "/",
        "etc.",
        "e.g.",
        "U.S.",
    ):
        assert piece in text, piece


def test_the_copy_gives_ptbtokenizers_known_tokens():
    for caption, tokens in KNOWN.items():
        assert python_tokenize(caption) == [t for t in tokens.split(" ") if t], caption


@needs_java
def test_ptbtokenizer_gives_the_known_tokens():
    captions = list(KNOWN)
    assert ptb_tokenize(captions) == [[t for t in KNOWN[c].split(" ") if t] for c in captions]


@needs_java
def test_the_copy_matches_ptbtokenizer_on_every_fixture_caption():
    captions = fixture_captions()
    ptb = ptb_tokenize(captions)
    mismatches = [
        (caption, java, python_tokenize(caption))
        for caption, java in zip(captions, ptb)
        if python_tokenize(caption) != java
    ]
    assert not mismatches, mismatches[:5]
    assert sum(len(tokens) for tokens in ptb) > 2000  # the run gave back real token lists


@needs_java
def test_one_caption_does_not_change_its_neighbours_tokens():
    # CoreNLP looks past a line's end ("etc." before a capitalised line keeps a period token of its
    # own); the separator lines keep each caption's tokens its own, as the copy assumes
    alone = ptb_tokenize(["he waves, etc."])
    assert ptb_tokenize(["he waves, etc.", "The man walks"])[0] == alone[0] == python_tokenize("he waves, etc.")
    # the official file's last line has no line end after it: "they're" there would be "they ` re"
    assert ptb_tokenize(["a person walks", "they're"])[1] == ["they", "'re"]


def test_tokenize_captions_says_which_tokenizer(monkeypatch):
    tokens, used = tokenize_captions(["The man's hand."], PYTHON)
    assert (tokens, used) == ([["the", "man", "'s", "hand"]], PYTHON)
    monkeypatch.setattr(caption_tokenizer, "java_available", lambda: False)
    assert tokenize_captions(["a man"]) == ([["a", "man"]], PYTHON)
    with pytest.raises(ValueError, match="tokenizer"):
        tokenize_captions(["a man"], "nltk")


def test_a_failed_java_run_falls_back_to_the_copy(monkeypatch):
    def broken(captions):
        raise RuntimeError("PTBTokenizer gave back 0 of 2 lines")

    monkeypatch.setattr(caption_tokenizer, "java_available", lambda: True)
    monkeypatch.setattr(caption_tokenizer, "ptb_tokenize", broken)
    with pytest.warns(RuntimeWarning, match="pure-Python"):
        assert tokenize_captions(["a man's wave"]) == ([["a", "man", "'s", "wave"]], PYTHON)
    with pytest.raises(RuntimeError):
        tokenize_captions(["a man"], PTB)


@needs_java
def test_one_ptbtokenizer_call_tokenises_a_batch_quickly():
    captions = (fixture_captions() * 3)[:500]
    start = time.perf_counter()
    tokens = ptb_tokenize(captions)
    seconds = time.perf_counter() - start
    assert len(tokens) == 500 and tokens[0] == ["a", "person", "walks", "counter-clockwise", "in", "a", "circle"]
    assert seconds < 30  # one Java start for the batch (about a second), not one per caption


# -- the metrics against the official pipeline -----------------------------------------------------
CANDIDATES = [
    "a person walks counter-clockwise in a circle.",
    "the man's left hand waves 2.5 times",
    "someone doesn't stop: they jump, then kick!",
    "a person can't keep still (he's nervous) and hops twice.",
    "the woman turns 90 degrees to the left, then walks forward.",
    "a man kicks with his right leg -- hard -- and stumbles.",
    "a person squats, i.e. bends the knees, 3 times",
    'A figure waves "hello" with the left hand.',
]
REFERENCES = [
    [
        "someone walks in a counter-clockwise circle.",
        "a person walks around counter-clockwise.",
        "the person is walking in a circle, counter-clockwise.",
    ],
    [
        "a man waves his left hand twice.",
        "the man's left hand waves a few times.",
        "a person waves with the left hand.",
    ],
    [
        "someone jumps and then kicks without stopping.",
        "a person jumps, then kicks!",
        "they don't stop: a jump, a kick.",
    ],
    ["a nervous person hops twice.", "someone can't stand still and hops 2 times.", "a person hops twice in place."],
    ["a woman turns left 90 degrees and walks forward.", "the woman turns to her left, then walks ahead."],
    ["a man kicks hard with his right leg and stumbles.", "a person kicks with the right foot and loses balance."],
    ["a person squats three times.", "someone bends the knees 3 times, squatting.", "a person does 3 squats."],
    ["a person waves with the left hand.", "someone says 'hello' and waves the left hand."],
]


def _official(candidates, references) -> dict[str, float]:
    """The COCO caption pipeline (pycocoevalcap's COCOEvalCap): PTBTokenizer on the references and on
    the candidates, then the scorers."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    gts = {i: [{"caption": r} for r in refs] for i, refs in enumerate(references)}
    res = {i: [{"caption": c}] for i, c in enumerate(candidates)}
    tokenizer = PTBTokenizer()
    gts, res = tokenizer.tokenize(gts), tokenizer.tokenize(res)
    with contextlib.redirect_stdout(io.StringIO()):
        bleu, _ = Bleu(4).compute_score(gts, res)
    rouge, _ = Rouge().compute_score(gts, res)
    cider, _ = Cider().compute_score(gts, res)
    return {"bleu1": bleu[0], "bleu4": bleu[3], "rougeL": rouge, "cider": cider}


@needs_java
@pytest.mark.parametrize("tokenizer", [PTB, PYTHON])
def test_corpus_scores_equal_the_official_pipeline(tokenizer):
    from training.eval.caption_metrics import corpus_scores

    official = _official(CANDIDATES, REFERENCES)
    ours = corpus_scores(CANDIDATES, REFERENCES, tokenizer=tokenizer)
    assert ours["tokenizer"] == tokenizer
    for name, value in official.items():
        assert ours[name] == pytest.approx(value, abs=1e-9), name
    assert 0.1 < official["bleu4"] < official["bleu1"] < 1.0 and official["cider"] > 0.5  # not a trivial case


def test_corpus_scores_and_rows_record_the_tokenizer():
    from training.eval.caption_metrics import FIGURES, _tokenizers, caption_row, corpus_scores

    scores = corpus_scores(CANDIDATES, REFERENCES, tokenizer=PYTHON)
    assert scores["tokenizer"] == PYTHON
    # the copy's tokens, not the old letters-and-apostrophes split: "man 's" matches the reference
    assert scores == corpus_scores(CANDIDATES, REFERENCES, tokenizer=PYTHON)

    class Bert:
        def f1(self, candidates, references):
            return np.ones(len(candidates))

    rng = np.random.default_rng(0)
    row = caption_row(CANDIDATES, REFERENCES, rng.normal(size=(8, 4)), rng.normal(size=(8, 4)), Bert())
    assert set(row) == set(FIGURES) | {"tokenizer"}
    assert row["tokenizer"] in (PTB, PYTHON) and row["top1"] is None and row["bleu1"] > 10
    # evaluate_m2t's settings name the rows' tokeniser (both, should Java fail part-way)
    assert _tokenizers([{"tokenizer": PTB}, {"tokenizer": PTB}]) == PTB
    assert _tokenizers([{"tokenizer": PYTHON}, {"tokenizer": PTB}]) == f"{PTB} + {PYTHON}"
