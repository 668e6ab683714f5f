"""Captioning metrics (paper Table 4; protocol in docs/facts.md) and the LaMP-M2T evaluation.

Scorers (well-kept libraries, not our own):
    corpus_scores(candidates, references) -> {bleu1, bleu4, rougeL, cider, tokenizer}
        pycocoevalcap's Bleu(4), Rouge and Cider scorers (corpus-level BLEU, mean ROUGE-L and CIDEr-D
        over the items), each candidate against all its references, after the COCO pipeline's
        tokenisation (training.eval.caption_tokenizer): pycocoevalcap's PTBTokenizer (Stanford CoreNLP
        through `java`, one run for all the captions) where Java is installed, else its pure-Python
        copy, which gives the same tokens ("does n't", "man 's", "counter-clockwise", "2.5");
        `tokenizer` says which ("ptb" or "python-ptb-compatible"). Bleu's prints are silenced.
    BertScorer(model_path=None, layer=None).f1(candidates, references) -> (n,) F1 per candidate
        bert-score with a local BERT-family folder (default: the packaged all-MiniLM-L6-v2), the
        given layer (default: the last), the best reference per candidate. Empty or whitespace-only
        candidates score 0 and empty references are dropped before bert-score sees them (it crashes
        on empty strings with transformers 5); no baseline rescaling (it needs a download), so the
        values are raw F1, not comparable to the paper's rescaled 32.7.
    family_side_agreement(caption, actions) -> bool
        the caption (read by caption_checks.parse_caption) names every action family of the
        corpus's generator key, the key's side where it has one, and no other family.

`evaluate_m2t(trained, reader, split, ...)` captions every clip of a split greedily and at most
`beam_clips` of them with beam search (and the shipped decoding: LaMP's pick among the beams and the
captioner's `rerank_samples` samples), scores each against all reference captions, and scores the
ground truth's own leave-one-out captions (caption 0 against the others) as a reference row;
R-Precision top-1/top-3 and MM-Dist of the captions come from the LaMP evaluator (text embeddings
of the captions against the clips' pooled motion embeddings, batches of 32 in a fixed shuffled order).
Figures are in Table 4's units: BLEU, ROUGE-L, CIDEr and BertScore x 100, R-Precision as fractions.

`lamp_bertscore(trained, motion, frames, references, bert) -> LampBertScore` is the paper's
LaMP-BertScore for generated motion (Table 1): greedy captions (`caption_motions`) scored per motion;
`eval t2m --m2t RUN` reports it.
"""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import torch

from training.eval.caption_tokenizer import python_tokenize, tokenize_captions

if TYPE_CHECKING:
    from backend.models.m2t import CaptionerInputs

FIGURES = ("top1", "top3", "mm_dist", "bertscore", "bleu1", "bleu4", "rougeL", "cider")
SCALED = ("bertscore", "bleu1", "bleu4", "rougeL", "cider")  # reported x 100, as in Table 4
BATCH = 32

# Generator-key families that caption_checks names differently, and the key parameter holding the side.
CLAIM_ACTION = {"raise_arms": "raise", "stand": "idle"}
SIDE_PARAMETER = {
    "kick": "side",
    "punch": "side",
    "wave": "side",
    "raise_arms": "side",
    "turn": "direction",
    "look_around": "first",
}
# Families whose captions may leave the side unsaid ("a person glances around"; "turns around" for a
# half turn, which people rarely give a side); the others must state it.
SIDE_OPTIONAL = {"look_around"}


def _side_optional(action: dict) -> bool:
    if action["family"] == "turn":
        return float(action.get("params", {}).get("angle", 0)) >= 180
    return action["family"] in SIDE_OPTIONAL


def tokenize(text: str) -> list[str]:
    """One caption's tokens as the COCO pipeline makes them (PTBTokenizer's, lowercased, punctuation
    dropped), by the pure-Python copy: no Java run per caption."""
    return python_tokenize(text)


def corpus_scores(
    candidates: Sequence[str], references: Sequence[Sequence[str]], tokenizer: str | None = None
) -> dict[str, float | str]:
    """BLEU@1, BLEU@4, ROUGE-L, CIDEr-D (fractions, CIDEr on its own 0..10 scale) of candidates
    against their references, and which tokeniser split the captions (`tokenizer`: "ptb" or
    "python-ptb-compatible"; None picks, see caption_tokenizer.tokenize_captions). Items whose
    references are all empty (no tokens) are skipped; an empty candidate scores as a caption with no
    matching words."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge

    if len(candidates) != len(references):
        raise ValueError(f"{len(candidates)} candidates but {len(references)} reference lists")
    texts = list(candidates) + [r for refs in references for r in refs]
    tokens, used = tokenize_captions(texts, tokenizer)  # one batch: one Java run
    joined = iter([" ".join(words) for words in tokens])
    candidate_texts = [next(joined) for _ in candidates]
    gts, res = {}, {}
    for index, refs in enumerate(references):
        kept = [text for text in (next(joined) for _ in refs) if text]
        if kept:
            gts[index] = kept
            res[index] = [candidate_texts[index]]
    if not gts:
        raise ValueError("no item has a non-empty reference caption")
    with contextlib.redirect_stdout(io.StringIO()):  # Bleu prints its statistics
        bleu, _ = Bleu(4).compute_score(gts, res)
    rouge, _ = Rouge().compute_score(gts, res)
    cider, _ = Cider().compute_score(gts, res)
    return {
        "bleu1": float(bleu[0]),
        "bleu4": float(bleu[3]),
        "rougeL": float(rouge),
        "cider": float(cider),
        "tokenizer": used,
    }


class BertScorer:
    """bert-score F1 with a local model, loaded once."""

    def __init__(
        self,
        model_path: str | Path | None = None,
        layer: int | None = None,
        device: str | torch.device = "cpu",
        batch_size: int = 64,
    ):
        import os

        from bert_score import BERTScorer

        from backend.models.lamp import resolve_bert_path

        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        path = resolve_bert_path(model_path)
        config_path = path / "config.json"
        if not config_path.is_file():
            raise ValueError(f"BertScore model folder {path} has no config.json")
        model_config = json.loads(config_path.read_text())
        layers = int(model_config["num_hidden_layers"])
        layer = layers if layer is None else int(layer)
        if not 1 <= layer <= layers:
            raise ValueError(f"BertScore layer must be in 1..{layers} for {path}; got {layer}")
        self.model_path, self.layer = path, layer
        from transformers.utils import logging as hf_logging

        verbosity, bars = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
        hf_logging.set_verbosity_error()
        hf_logging.disable_progress_bar()
        try:
            self._scorer = BERTScorer(
                model_type=str(path), num_layers=layer, batch_size=batch_size, device=str(device), idf=False, lang=None
            )
        finally:
            hf_logging.set_verbosity(verbosity)
            if bars:
                hf_logging.enable_progress_bar()
        # A folder saved without a tokenizer length limit makes bert-score's truncation overflow.
        positions = int(model_config.get("max_position_embeddings", 512))
        tokenizer = self._scorer._tokenizer
        if not tokenizer.model_max_length or tokenizer.model_max_length > positions:
            tokenizer.model_max_length = positions

    def f1(self, candidates: Sequence[str], references: Sequence[Sequence[str]]) -> np.ndarray:
        """(n,) F1 of each candidate against its best reference; 0 for an empty candidate; NaN where
        every reference is empty."""
        if len(candidates) != len(references):
            raise ValueError(f"{len(candidates)} candidates but {len(references)} reference lists")
        scores = np.full(len(candidates), np.nan)
        rows, cands, refs = [], [], []
        for index, (candidate, item_refs) in enumerate(zip(candidates, references)):
            kept = [r.strip() for r in item_refs if r and r.strip()]
            if not kept:
                continue
            if not candidate or not candidate.strip():
                scores[index] = 0.0
                continue
            rows.append(index)
            cands.append(candidate.strip())
            refs.append(kept)
        if rows:
            _, _, f1 = self._scorer.score(cands, refs)
            scores[rows] = f1.cpu().numpy()
        return scores


def is_procedural_key(actions: Sequence[dict]) -> bool:
    """Whether a generator key's actions are all families of the procedural corpus."""
    from training.corpus.actions import FAMILIES

    return all(action.get("family") in FAMILIES for action in actions)


def family_side_agreement(caption: str, actions: Sequence[dict]) -> bool:
    """Does `caption` name the families of the generator key `actions` ([{family, params}]), each
    lateral family's side, and no family outside the key?"""
    from training.eval.caption_checks import parse_caption

    claims = parse_caption(caption)
    if not claims:
        return False
    wanted = {CLAIM_ACTION.get(a["family"], a["family"]) for a in actions}
    named = {claim.action for claim in claims}
    if named != wanted:
        return False
    for action in actions:
        family = action["family"]
        parameter = SIDE_PARAMETER.get(family)
        side = action.get("params", {}).get(parameter) if parameter else None
        if side not in ("left", "right", "both"):
            continue
        sides = {claim.side for claim in claims if claim.action == CLAIM_ACTION.get(family, family)}
        if side in sides:
            continue
        if _side_optional(action) and sides == {None}:
            continue
        return False
    return True


# -- the evaluation --------------------------------------------------------------------------------
def caption_row(
    candidates: Sequence[str],
    references: Sequence[Sequence[str]],
    text_embeddings: np.ndarray,
    motion_embeddings: np.ndarray,
    bert: BertScorer,
    seed: int = 0,
) -> dict[str, float | None]:
    """One Table 4 row: R-Precision (batches of 32 in a seeded shuffled order), MM-Dist, BertScore,
    BLEU@1/@4, ROUGE-L, CIDEr; scaled as in the table; and `tokenizer`, the captions' tokeniser."""
    from training.eval.t2m_metrics import r_precision

    row: dict[str, float] = {}
    order = np.random.default_rng(seed).permutation(len(candidates))
    if len(candidates) >= BATCH:
        figures = r_precision(text_embeddings[order], motion_embeddings[order], batch=BATCH, top=3)
        row.update(top1=figures["top1"], top3=figures["top3"], mm_dist=figures["mm_dist"])
    else:
        row.update(top1=None, top3=None, mm_dist=None)  # R-Precision needs one full batch of 32
    row["bertscore"] = float(np.nanmean(bert.f1(candidates, references)))
    row.update(corpus_scores(candidates, references))
    for name in SCALED:
        row[name] *= 100.0
    return {**{name: row[name] for name in FIGURES}, "tokenizer": row["tokenizer"]}


@dataclass
class M2TReport:
    figures: dict
    samples: list[dict] = field(default_factory=list)

    def markdown(self) -> str:
        head = (
            "| Method | R-Prec. top-1 | top-3 | MM-Dist | BertScore | BLEU@1 | BLEU@4 | ROUGE-L | CIDEr |\n"
            "|---|---|---|---|---|---|---|---|---|"
        )
        lines = [head]
        settings = self.figures["settings"]
        names = {
            "ground_truth": f"Ground truth (leave-one-out, n = {settings['ground_truth_clips']})",
            "beam": f"LaMP-M2T, beam {settings['beams']} (n = {settings['beam_clips']})",
            "beam_rerank": f"LaMP-M2T, {rerank_pool(settings)}, LaMP-reranked (n = {settings['beam_clips']})",
            "greedy": f"LaMP-M2T, greedy (n = {settings['clips']})",
        }
        for key in ("ground_truth", "beam", "beam_rerank", "greedy"):
            row = self.figures.get(key)
            if row:
                lines.append(f"| {names[key]} | " + " | ".join(_format(row[name]) for name in FIGURES) + " |")
        checks = self.figures.get("family_side")
        if checks:
            lines.append("")
            lines.append(
                "Caption names the generator key's action families and sides, and no other family: "
                + ", ".join(
                    f"{key} {_format(value['rate'])} ({value['passed']}/{value['n']})" for key, value in checks.items()
                )
            )
        lines.append("")
        lines.append(
            f"BertScore: raw F1 x 100 with {settings['bertscore_model']} layer {settings['bertscore_layer']} "
            "(no baseline rescaling; not comparable to the paper's value)."
        )
        return "\n".join(lines)


def rerank_pool(settings: dict, with_width: bool = True) -> str:
    """What LaMP reranks, in words: "beam 5" or "beam 5 + 5 samples" ("beam + 5 samples" without the width)."""
    extra = settings.get("rerank_samples", 0)
    beam = f"beam {settings.get('beams', 5)}" if with_width else "beam"
    return beam + (f" + {extra} samples" if extra else "")


def _format(value: float) -> str:
    return "n/a" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:.3f}"


@torch.no_grad()
def embed_clips(trained, reader, clips: Sequence, batch_size: int = 32) -> tuple[CaptionerInputs, np.ndarray]:
    """(what the captioner reads of each clip, on the CPU; pooled LaMP motion embeddings (N, D)) of the
    clips' first frames (as the captioner was trained: training.stages.m2t.clip_frames)."""
    from training.stages.m2t import clip_captioner_inputs

    inputs = clip_captioner_inputs(
        trained.lamp,
        reader,
        clips,
        trained.max_frames,
        trained.captioner.device,
        with_tokens=trained.captioner.config.reads_motion_tokens,
        batch_size=batch_size,
    )
    reference = next(trained.lamp.model.parameters())
    with torch.no_grad():
        pooled = trained.lamp.model.motion_embedding_of(inputs.queries.to(reference.device, reference.dtype)).pooled
    return inputs, pooled.float().cpu().numpy()


@torch.no_grad()
def embed_texts(lamp_model, texts: Sequence[str], batch_size: int = 64) -> np.ndarray:
    return np.concatenate(
        [
            lamp_model.encode_text(list(texts[i : i + batch_size])).float().cpu().numpy()
            for i in range(0, len(texts), batch_size)
        ]
    )


def generate_captions(
    captioner,
    inputs: CaptionerInputs,
    beams: int,
    batch_size: int,
    max_new_tokens: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[list[str]]:
    """Every finished beam per clip (most likely first): one list per clip."""
    out: list[list[str]] = []
    for start in range(0, len(inputs), batch_size):
        out += captioner.caption_candidates(
            inputs[start : start + batch_size], beams=beams, max_new_tokens=max_new_tokens
        )
        if progress:
            progress(f"{'greedy' if beams == 1 else f'beam {beams}'}: {len(out)}/{len(inputs)} clips captioned")
    return out


def with_samples(
    captioner,
    inputs: CaptionerInputs,
    candidates: Sequence[Sequence[str]],
    batch_size: int,
    progress: Callable[[str], None] | None = None,
) -> list[list[str]]:
    """Captioner.with_samples in batches: each clip's candidates and the config's sampled captions."""
    out: list[list[str]] = []
    for start in range(0, len(inputs), batch_size):
        out += captioner.with_samples(inputs[start : start + batch_size], candidates[start : start + batch_size])
        if progress and captioner.config.rerank_samples:
            progress(f"{captioner.config.rerank_samples} samples: {len(out)}/{len(inputs)} clips captioned")
    return out


def evaluate_m2t(
    trained,
    reader,
    split: str = "test",
    *,
    keys: dict[str, list[dict]] | None = None,
    beams: int = 5,
    beam_clips: int = 200,
    batch_size: int = 16,
    bert: BertScorer | None = None,
    max_clips: int | None = None,
    seed: int = 0,
    samples: int = 10,
    progress: Callable[[str], None] | None = None,
) -> M2TReport:
    """Table 4 rows for `trained` (training.stages.m2t.TrainedM2T) on `split` of `reader`; `keys`
    maps source ids to generator-key actions for the family/side check (None: no check)."""
    from backend.models.m2t import rerank_by_lamp

    say = progress or (lambda message: None)
    clips = [
        clip for clip in reader.clips(split, captions=True) if any(caption.text.strip() for caption in clip.captions)
    ]
    if max_clips is not None:
        clips = clips[:max_clips]
    if not clips:
        raise ValueError(f"{reader.root}: split {split!r} has no captioned clips")
    bert = bert or BertScorer()
    references = [[caption.text for caption in clip.captions] for clip in clips]
    inputs, motion = embed_clips(trained, reader, clips)
    say(f"embedded {len(clips)} clips")
    lamp_model = trained.lamp.model

    figures: dict = {}
    greedy = [options[0] for options in generate_captions(trained.captioner, inputs, 1, batch_size, progress=say)]
    figures["greedy"] = caption_row(greedy, references, embed_texts(lamp_model, greedy), motion, bert, seed)
    beam_rows = np.sort(np.random.default_rng(seed).permutation(len(clips))[: min(beam_clips, len(clips))])
    beam_candidates = (
        generate_captions(trained.captioner, inputs[beam_rows], beams, max(1, batch_size // beams) * 2, progress=say)
        if beams > 1
        else [[greedy[i]] for i in beam_rows]
    )
    beam = [options[0] for options in beam_candidates]
    beam_references = [references[i] for i in beam_rows]
    figures["beam"] = caption_row(beam, beam_references, embed_texts(lamp_model, beam), motion[beam_rows], bert, seed)
    # The same beams and the config's sampled captions, the one LaMP matches best kept (M2TConfig.rerank
    # and rerank_samples: the shipped decoding). R-Precision and MM-Dist of
    # this row use LaMP both to choose and to judge, so they flatter it; the other figures do not.
    reranked = None
    extra = trained.captioner.config.rerank_samples  # the shipped decoding: sampled captions join the beams
    if beams > 1:
        pool = with_samples(
            trained.captioner, inputs[beam_rows], beam_candidates, max(1, batch_size // max(1, extra)) * 2, progress=say
        )
        reranked = rerank_by_lamp(lamp_model, inputs[beam_rows].to(trained.captioner.device), pool)
        figures["beam_rerank"] = caption_row(
            reranked, beam_references, embed_texts(lamp_model, reranked), motion[beam_rows], bert, seed
        )

    loo = [i for i, refs in enumerate(references) if sum(bool(r.strip()) for r in refs) >= 2]
    gt_candidates = [next(r for r in references[i] if r.strip()) for i in loo]
    gt_references = [[r for r in references[i] if r.strip()][1:] for i in loo]
    if loo:
        figures["ground_truth"] = caption_row(
            gt_candidates, gt_references, embed_texts(lamp_model, gt_candidates), motion[loo], bert, seed
        )

    if keys is not None:
        checks = {}
        decodings = [("greedy", greedy, range(len(clips))), ("beam", beam, beam_rows)]
        if reranked is not None:
            decodings.append(("beam_rerank", reranked, beam_rows))
        for name, texts, rows in decodings + [("ground_truth", gt_candidates, loo)]:
            # the checkers know the corpus's families only; a merged folder's real clips are judged elsewhere
            judged = [
                (text, keys[clips[i].source_id])
                for text, i in zip(texts, rows)
                if clips[i].source_id in keys and is_procedural_key(keys[clips[i].source_id])
            ]
            verdicts = [(len(actions), family_side_agreement(text, actions)) for text, actions in judged]
            checks[name] = _rate(verdicts)
            # by the number of actions in the clip: compositions are where captions go wrong
            checks[name]["by_actions"] = {
                str(count): _rate([v for v in verdicts if v[0] == count])
                for count in sorted({count for count, _ in verdicts})
            }
        figures["family_side"] = checks
    figures["settings"] = {
        "split": split,
        "clips": len(clips),
        "beams": beams,
        "beam_clips": int(len(beam_rows)),
        "rerank_samples": extra if beams > 1 else 0,
        "sample_temperature": trained.captioner.config.sample_temperature,
        "sample_seed": trained.captioner.config.sample_seed,
        "ground_truth_clips": len(loo),
        "batch": BATCH,
        "seed": seed,
        "evaluator": "lamp",
        "bertscore_model": str(bert.model_path),
        "bertscore_layer": bert.layer,
        "tokenizer": _tokenizers(
            figures[key] for key in ("greedy", "beam", "beam_rerank", "ground_truth") if key in figures
        ),
        "units": "BLEU, ROUGE-L, CIDEr, BertScore x 100; R-Precision fractions",
    }
    beam_of = {int(row): text for row, text in zip(beam_rows, beam)}
    reranked_of = dict(zip((int(row) for row in beam_rows), reranked or beam))
    shown = [
        {
            "id": clips[i].id,
            "greedy": greedy[i],
            "beam": beam_of[int(i)],
            "beam_rerank": reranked_of[int(i)],
            "references": references[i],
        }
        for i in beam_rows[:samples]
    ]  # clips with every decoding
    return M2TReport(figures=figures, samples=shown)


def _tokenizers(rows) -> str:
    """The tokeniser the rows' BLEU/ROUGE-L/CIDEr used: "ptb" or "python-ptb-compatible" (both, joined
    by " + ", if Java failed part-way)."""
    return " + ".join(sorted({row["tokenizer"] for row in rows}))


def _rate(verdicts: Sequence[tuple[int, bool]]) -> dict:
    passed = sum(ok for _, ok in verdicts)
    return {"passed": passed, "n": len(verdicts), "rate": passed / len(verdicts) if verdicts else None}


def read_key_actions(data_dir: str | Path) -> dict[str, list[dict]] | None:
    """source id -> generator-key actions ([{family, params}]) from <data>/keys, None without keys/."""
    from training.eval.retrieval import read_generator_keys

    keys = read_generator_keys(data_dir)
    return None if keys is None else {source: json.loads(value) for source, value in keys.items()}


@dataclass
class LampBertScore:
    """LaMP-BertScore (paper Table 1, docs/facts.md) of a batch of motions: per motion the F1 x 100 of
    its greedy caption against its best reference (NaN where every reference is empty), and the
    captions."""

    scores: np.ndarray  # (n,)
    captions: list[str]

    @property
    def mean(self) -> float:
        return float(np.nanmean(self.scores))


def _same_normalizer(a, b) -> bool:
    return a is b or (np.array_equal(a.mean, b.mean) and np.array_equal(a.std, b.std))


@torch.no_grad()
def motion_captioner_inputs(
    trained, motion: torch.Tensor, frames: torch.Tensor, *, source_normalizer=None, batch_size: int = 32
) -> CaptionerInputs:
    """What the captioner reads (backend.models.m2t.CaptionerInputs, on the CPU) of motions (B, T, D)
    normalised with `source_normalizer` (None: the captioner's LaMP run's) with `frames` (B,) real
    frames, each cut to its first `trained.max_frames` frames as in training.
    `trained`: training.stages.m2t.TrainedM2T."""
    from backend.models.m2t import CaptionerInputs, captioner_inputs

    if motion.ndim != 3 or frames.ndim != 1 or frames.shape[0] != motion.shape[0]:
        raise ValueError(
            f"motion must be (batch, frames, dims) with one length each; got {tuple(motion.shape)} "
            f"and {tuple(frames.shape)} lengths"
        )
    own = trained.lamp.normalizer
    if source_normalizer is not None and not _same_normalizer(source_normalizer, own):
        # normalised for another LaMP run: bring the motion into the captioner's LaMP statistics
        motion = torch.from_numpy(own.normalize(source_normalizer.denormalize(motion.cpu().double().numpy()))).float()
    frames = frames.cpu().clamp(max=trained.max_frames)
    device = trained.captioner.device
    with_tokens = trained.captioner.config.reads_motion_tokens
    out = []
    for start in range(0, motion.shape[0], batch_size):
        rows = slice(start, start + batch_size)
        chunk_frames = frames[rows]
        chunk = motion[rows, : int(chunk_frames.max())]
        tokens = trained.lamp.encoder(chunk.to(device), chunk_frames.to(device))
        out.append(captioner_inputs(trained.lamp.model, tokens.features, tokens.lengths, with_tokens).to("cpu"))
    return CaptionerInputs.cat(out)


def caption_motions(
    trained, motion: torch.Tensor, frames: torch.Tensor, *, source_normalizer=None, batch_size: int = 32
) -> list[str]:
    """Greedy captions of motions (see `motion_captioner_inputs` for the arguments), batched."""
    inputs = motion_captioner_inputs(
        trained, motion, frames, source_normalizer=source_normalizer, batch_size=batch_size
    )
    return [options[0] for options in generate_captions(trained.captioner, inputs, 1, batch_size)]


def lamp_bertscore(
    trained,
    motion: torch.Tensor,
    frames: torch.Tensor,
    references: Sequence[Sequence[str]],
    bert: BertScorer,
    *,
    source_normalizer=None,
    batch_size: int = 32,
) -> LampBertScore:
    """LaMP-BertScore: greedy captions of motions (e.g. Stage 3's generations for the test prompts;
    see `caption_motions` for motion, frames and source_normalizer) BertScored against each motion's
    ground-truth captions `references`."""
    if motion.shape[0] != len(references) or frames.shape[0] != len(references):
        raise ValueError(f"{motion.shape[0]} motions, {frames.shape[0]} lengths, {len(references)} reference lists")
    captions = caption_motions(trained, motion, frames, source_normalizer=source_normalizer, batch_size=batch_size)
    return LampBertScore(scores=bert.f1(captions, references) * 100.0, captions=captions)
