"""A bundle judged on held-out real motion capture (a converted Bandai Namco folder) and on the
real CMU clips with human captions, through the Engine, as users run it.

    report = evaluate_real(engine, Path("data/bandai-namco"), cmu_dir=Path("../shared/data/cmu_kit14"))

Test takes are the split's original takes (their mirrored copies left out: they are not
independent). Each figure states its n.

- generation: one prompt per test take (its first caption), generated at the take's length, and
  embedded by the bundle's LaMP beside the real takes: FID against the real test takes, with a
  same-size real train subset against the same test takes as the reference; R-Precision in
  batches of 32 takes of 32 distinct (content, style) pairs, for the generations and for the real
  takes themselves; plausibility (backend.motion.plausibility) of both.
- style speeds: fixed prompts per style ("an elderly person walks forward", ...) for set 2's
  seven styles, walks and runs, against the real takes' mean speed per style (Spearman).
- captions: the bundle's captions of the real test takes: content named, side named where the
  take has one, and exactly one style word matching the label (set 2), with a confusion matrix.
- retrieval: text-to-motion and motion-to-text R@1 in batches of distinct pairs; the takes of the
  held-out pairs (never trained on) each in a batch of 31 takes of other pairs.
- cmu: "a person walks forward" against the 10 CMU clips (all 7 walks above the 3 others?),
  text-to-motion R@1 over their 10 human captions, and whether each walk's caption says walking.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.motion.plausibility import KEYS as PLAUSIBILITY_KEYS
from backend.motion.plausibility import plausibility, summarise
from training.data.real_captions import (
    STYLE_PHRASES,
    canonical_style,
    content_of_caption,
    side_of_caption,
    styles_in_caption,
)
from training.eval.t2m_metrics import fid, r_precision

BATCH = 32
SET2_STYLES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")
CMU_WALKS = ("CMU_07_03", "CMU_07_04", "CMU_07_05", "CMU_07_07", "CMU_07_08", "CMU_07_09", "CMU_07_11")
# the content a caption reader may name for each label's content (a turn is still a walk, etc.)
ACCEPTED_CONTENT = {
    "walk-turn-left": {"walk-turn-left"},
    "walk-turn-right": {"walk-turn-right"},
    "walk-left": {"walk-left"},
    "walk-right": {"walk-right"},
    "walk-back": {"walk-back"},
    "dash": {"dash", "run"},
    "bye": {"bye", "wave"},
}


@dataclass(frozen=True)
class RealClip:
    id: str
    content: str  # as the converter's key names it: walk, walk-turn-left, wave, raise, bye, ...
    style: str  # canonical
    side: str | None
    set_number: int
    captions: tuple[str, ...]
    features: np.ndarray  # (T, 263) raw
    joints: np.ndarray  # (T, 22, 3)

    @property
    def pair(self) -> tuple[str, str, str | None]:
        return self.content, self.style, self.side


def read_clips(data_dir: Path, split: str, originals_only: bool = True) -> list[RealClip]:
    """The clips of a converted real folder's split, with their labels from keys/."""
    ids = [
        line.strip() for line in (data_dir / f"{split}.txt").read_text(encoding="utf-8").splitlines() if line.strip()
    ]
    clips = []
    for clip_id in ids:
        key = json.loads((data_dir / "keys" / f"{clip_id}.json").read_text(encoding="utf-8"))
        if originals_only and key.get("mirrored"):
            continue
        action = key["actions"][0]
        params = action["params"]
        clips.append(
            RealClip(
                id=clip_id,
                content=action["family"].split(":", 1)[-1],
                style=canonical_style(params["style"]),
                side=params.get("side"),
                set_number=int(params.get("set", 0)),
                captions=tuple(key["captions"]),
                features=np.load(data_dir / "new_joint_vecs" / f"{clip_id}.npy").astype(np.float64),
                joints=np.load(data_dir / "new_joints" / f"{clip_id}.npy").astype(np.float64),
            )
        )
    return clips


def distinct_pair_batches(pairs: list[tuple], rng: np.random.Generator, batch: int = BATCH) -> list[list[int]]:
    """Batches of `batch` indices whose pairs are all different (greedy over a shuffled order);
    clips left without a full batch are not used."""
    open_batches: list[list[int]] = []
    full: list[list[int]] = []
    for index in rng.permutation(len(pairs)):
        for members in open_batches:
            if all(pairs[m] != pairs[index] for m in members):
                members.append(int(index))
                if len(members) == batch:
                    open_batches.remove(members)
                    full.append(members)
                break
        else:
            open_batches.append([int(index)])
    return full


def _interval(values: list[float]) -> list[float]:
    values = [v for v in values if v is not None and np.isfinite(v)]
    if not values:
        return [float("nan"), float("nan")]
    half = 1.96 * float(np.std(values)) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
    return [float(np.mean(values)), half]


def _rate(hits: int, n: int) -> dict:
    """A share with its 95% Wilson interval and n."""
    if n == 0:
        return {"rate": None, "ci95": [None, None], "n": 0}
    p, z = hits / n, 1.96
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return {"rate": round(p, 4), "ci95": [round(centre - half, 4), round(centre + half, 4)], "n": n, "hits": hits}


def _generate_at_lengths(engine, texts: list[str], frames: list[int], seed: int) -> list:
    """One sample per text at its own length (a multiple of 4), grouped by length."""
    out: list = [None] * len(texts)
    by_length: dict[int, list[int]] = {}
    for i, length in enumerate(frames):
        by_length.setdefault(length, []).append(i)
    for length, rows in sorted(by_length.items()):
        for start in range(0, len(rows), BATCH):
            part = rows[start : start + BATCH]
            generated = engine.generate([texts[i] for i in part], frames=length, seed=seed + part[0])
            for i, generation in zip(part, generated):
                out[i] = generation.samples[0]
    return out


def generation_figures(engine, test: list[RealClip], train: list[RealClip], repeats: int, seed: int) -> dict:
    max_frames = engine.max_frames
    frames = [max(4 * 10, min(max_frames, len(c.features)) // 4 * 4) for c in test]
    texts = [c.captions[0] for c in test]
    text_emb = engine.embed_text(texts)
    real_emb = engine.embed_motion([c.features for c in test], pooled=True)
    pairs = [c.pair for c in test]
    per: dict[str, list[float]] = {
        k: [] for k in ("fid", "fid_train_subset", "top1", "top3", "real_top1", "real_top3", "shuffled_top3")
    }
    generated_plausibility: list[dict] = []
    for r in range(repeats):
        rng = np.random.default_rng(seed + r)
        samples = _generate_at_lengths(engine, texts, frames, seed=seed + 1000 * r)
        gen_emb = engine.embed_motion([s.features for s in samples], pooled=True)
        per["fid"].append(fid(gen_emb, real_emb))
        subset = rng.choice(len(train), size=min(len(test), len(train)), replace=False)
        train_emb = engine.embed_motion([train[i].features for i in subset], pooled=True)
        per["fid_train_subset"].append(fid(train_emb, real_emb))
        order = [i for b in distinct_pair_batches(pairs, rng) for i in b]
        if order:
            gen = r_precision(text_emb[order], gen_emb[order])
            real = r_precision(text_emb[order], real_emb[order])
            shifted = np.roll(text_emb[order].reshape(-1, BATCH, text_emb.shape[1]), 1, axis=1).reshape(
                -1, text_emb.shape[1]
            )
            per["top1"].append(gen["top1"])
            per["top3"].append(gen["top3"])
            per["real_top1"].append(real["top1"])
            per["real_top3"].append(real["top3"])
            per["shuffled_top3"].append(r_precision(shifted, gen_emb[order])["top3"])
        if r == 0:
            generated_plausibility = [plausibility(s.joints, s.features[:, 259:263]) for s in samples]
    real_plausibility = [plausibility(c.joints, c.features[:, 259:263]) for c in test]
    batches = len(distinct_pair_batches(pairs, np.random.default_rng(seed)))
    return {
        **{k: _interval(v) for k, v in per.items()},
        "n": len(test),
        "embedding_dim": int(text_emb.shape[1]),
        "repeats": repeats,
        "r_precision_batches": batches,
        "r_precision_takes": batches * BATCH,
        "plausibility": {"generated": summarise(generated_plausibility), "real": summarise(real_plausibility)},
        "prompts": "each test take's first caption, at the take's length (a multiple of 4 frames)",
    }


def _speed(joints: np.ndarray, fps: float) -> float:
    """Mean horizontal speed of the pelvis (m/s) over the clip: its displacement over the duration."""
    travel = joints[-1, 0, [0, 2]] - joints[0, 0, [0, 2]]
    return float(np.linalg.norm(travel) / ((len(joints) - 1) / fps))


def style_prompt(style: str, verb: str) -> str:
    subject = "a person" if style == "normal" else STYLE_PHRASES[style][0][0]
    return f"{subject} {verb} forward"


def style_speed_figures(engine, clips: list[RealClip], samples: int, seed: int) -> dict:
    """Per content (walk, run): the real takes' and the generations' mean speed per set-2 style."""
    from scipy.stats import spearmanr

    fps = engine.bundle.fps
    figures = {}
    for content, verb in (("walk", "walks"), ("run", "runs")):
        real, generated, prompts = {}, {}, {}
        for style in SET2_STYLES:
            takes = [c for c in clips if c.set_number == 2 and c.content == content and c.style == style]
            if not takes:
                continue
            real[style] = float(np.mean([_speed(c.joints, fps) for c in takes]))
            prompts[style] = style_prompt(style, verb)
            result = engine.generate([prompts[style]], seed=seed, samples=samples)[0]
            generated[style] = float(np.mean([_speed(s.joints, fps) for s in result.samples]))
        styles = sorted(real)
        rho = (
            float(spearmanr([real[s] for s in styles], [generated[s] for s in styles]).statistic)
            if len(styles) > 2
            else None
        )
        figures[content] = {
            "real_speed": real,
            "generated_speed": generated,
            "prompts": prompts,
            "spearman": rho,
            "samples_per_prompt": samples,
            "real_takes": {
                s: sum(1 for c in clips if c.set_number == 2 and c.content == content and c.style == s) for s in styles
            },
        }
    return figures


def caption_figures(engine, test: list[RealClip], beams: int | None) -> dict:
    captions = []
    for start in range(0, len(test), BATCH):
        captions += engine.caption([c.features for c in test[start : start + BATCH]], beams=beams)
    content_hits = side_hits = side_n = style_hits = style_n = 0
    confusion: dict[str, dict[str, int]] = {}
    samples = []
    for clip, caption in zip(test, captions):
        named = content_of_caption(caption)
        if named in ACCEPTED_CONTENT.get(clip.content, {clip.content}):
            content_hits += 1
        if clip.side is not None:
            side_n += 1
            side_hits += side_of_caption(caption) == clip.side
        if clip.set_number == 2:
            styles = styles_in_caption(caption)
            said = styles[0] if len(styles) == 1 else "normal" if not styles else "several"
            style_n += 1
            style_hits += said == clip.style
            confusion.setdefault(clip.style, {}).setdefault(said, 0)
            confusion[clip.style][said] += 1
        if len(samples) < 24:
            samples.append({"id": clip.id, "caption": caption, "reference": clip.captions[0]})
    return {
        "content": _rate(content_hits, len(test)),
        "side": _rate(side_hits, side_n),
        "style_set2": _rate(style_hits, style_n),
        "style_chance": round(1 / len(SET2_STYLES), 4),
        "style_confusion": confusion,
        "beams": beams,
        "samples": samples,
    }


def retrieval_figures(engine, test: list[RealClip], heldout_ids: set[str], seed: int) -> dict:
    text_emb = engine.embed_text([c.captions[0] for c in test])
    motion_emb = engine.embed_motion([c.features for c in test], pooled=True)
    pairs = [c.pair for c in test]
    rng = np.random.default_rng(seed)
    t2m = m2t = 0
    batches = distinct_pair_batches(pairs, rng)
    for members in batches:
        similarity = text_emb[members] @ motion_emb[members].T
        t2m += int((np.argmax(similarity, axis=1) == np.arange(len(members))).sum())
        m2t += int((np.argmax(similarity, axis=0) == np.arange(len(members))).sum())
    n = len(batches) * BATCH
    held = [i for i, c in enumerate(test) if c.id in heldout_ids]
    held_hits = 0
    for i in held:
        others = [j for j in rng.permutation(len(test)) if pairs[j] != pairs[i] and test[j].id not in heldout_ids]
        chosen, seen = [], {pairs[i]}
        for j in others:
            if pairs[j] not in seen:
                chosen.append(j)
                seen.add(pairs[j])
            if len(chosen) == BATCH - 1:
                break
        members = [i] + chosen
        similarity = text_emb[i] @ motion_emb[members].T
        held_hits += int(np.argmax(similarity) == 0)
    return {
        "t2m_r1": _rate(t2m, n),
        "m2t_r1": _rate(m2t, n),
        "chance": 1 / BATCH,
        "heldout_t2m_r1": _rate(held_hits, len(held)),
    }


def cmu_figures(engine, cmu_dir: Path) -> dict:
    ids = [line.strip() for line in (cmu_dir / "test.txt").read_text().splitlines() if line.strip()]
    features = [np.load(cmu_dir / "new_joint_vecs" / f"{i}.npy").astype(np.float64) for i in ids]
    captions = [(cmu_dir / "texts" / f"{i}.txt").read_text().splitlines()[0].split("#")[0] for i in ids]
    motion = engine.embed_motion(features, pooled=True)
    walk_text = engine.embed_text(["a person walks forward"])[0]
    scores = motion @ walk_text
    walks = [k for k, i in enumerate(ids) if i in CMU_WALKS]
    others = [k for k in range(len(ids)) if k not in walks]
    human = engine.embed_text(captions) @ motion.T
    r1 = float(np.mean(np.argmax(human, axis=1) == np.arange(len(ids))))
    captioned = engine.caption([features[k] for k in walks]) if engine.bundle.has_stage("m2t") else []
    return {
        "walks_above_others": bool(min(scores[walks]) > max(scores[others])) if walks and others else None,
        "walks_ranked_above_every_other": int(sum(scores[k] > max(scores[others]) for k in walks)),
        "walks": len(walks),
        "others": len(others),
        "t2m_r1_human_captions": r1,
        "clips": len(ids),
        "chance": 1 / len(ids),
        "walk_captions": [
            {"id": ids[k], "caption": c, "says_walking": content_of_caption(c) == "walk"}
            for k, c in zip(walks, captioned)
        ],
    }


def evaluate_real(
    engine,
    data_dir: Path,
    *,
    cmu_dir: Path | None = None,
    repeats: int = 3,
    seed: int = 0,
    speed_samples: int = 8,
    beams: int | None = None,
    max_clips: int | None = None,
    progress=lambda message: None,
) -> dict:
    """Every figure of the module docstring, as one JSON-ready dict."""
    test = read_clips(data_dir, "test")
    train = read_clips(data_dir, "train")
    if max_clips is not None:
        rng = np.random.default_rng(seed)
        test = [test[i] for i in sorted(rng.choice(len(test), size=min(max_clips, len(test)), replace=False))]
    heldout_path = data_dir / "test_heldout.txt"
    heldout = set(heldout_path.read_text().split()) if heldout_path.is_file() else set()
    report: dict = {
        "data": str(data_dir),
        "test_takes": len(test),
        "train_takes": len(train),
        "heldout_takes": sum(1 for c in test if c.id in heldout),
        "seed": seed,
    }
    progress(f"generation: {len(test)} test takes x {repeats} repeats")
    report["generation"] = generation_figures(engine, test, train, repeats, seed)
    progress("style speeds")
    report["style_speeds"] = style_speed_figures(engine, train + test, speed_samples, seed)
    progress("retrieval")
    report["retrieval"] = retrieval_figures(engine, test, heldout, seed)
    if engine.bundle.has_stage("m2t"):
        progress(f"captions: {len(test)} test takes")
        report["captions"] = caption_figures(engine, test, beams)
        held = [c for c in test if c.id in heldout]
        if held:
            report["captions_heldout_pairs"] = caption_figures(engine, held, beams)
    if cmu_dir is not None and (cmu_dir / "test.txt").is_file():
        progress("CMU clips")
        report["cmu"] = cmu_figures(engine, cmu_dir)
    report["plausibility_keys"] = list(PLAUSIBILITY_KEYS)
    return report


def markdown(report: dict) -> str:
    """The report's headline figures as markdown lines (the JSON holds everything)."""
    g = report["generation"]

    def f(pair, digits=3):
        mean, half = pair
        return f"{mean:.{digits}f} ± {half:.{digits}f}" if half == half else f"{mean:.{digits}f}"

    lines = [
        f"Real test takes: {report['test_takes']} (held-out pairs {report['heldout_takes']}), train takes "
        f"{report['train_takes']}; {g['repeats']} repeats, LaMP embeddings of dim {g['embedding_dim']}",
        "",
        "| | top-1 | top-3 | FID |",
        "|---|---|---|---|",
        f"| generated | {f(g['top1'])} | {f(g['top3'])} | {f(g['fid'])} |",
        f"| real takes | {f(g['real_top1'])} | {f(g['real_top3'])} | {f(g['fid_train_subset'])} (train subset) |",
        f"| generated, prompts shifted | | {f(g['shuffled_top3'])} | |",
        "",
        "| plausibility | " + " | ".join(PLAUSIBILITY_KEYS) + " |",
        "|---|" + "---|" * len(PLAUSIBILITY_KEYS),
    ]
    for who in ("generated", "real"):
        row = g["plausibility"][who]
        lines.append(
            f"| {who} | "
            + " | ".join(
                "n/a" if row[k][0] is None else f"{row[k][0]:.4g} ± {row[k][1]:.2g}" for k in PLAUSIBILITY_KEYS
            )
            + " |"
        )
    for content, s in report["style_speeds"].items():
        lines.append(
            f"\n{content} speed by style (m/s), real / generated, Spearman {s['spearman']}: "
            + ", ".join(
                f"{style} {s['real_speed'][style]:.2f} / {s['generated_speed'][style]:.2f}" for style in s["real_speed"]
            )
        )
    r = report["retrieval"]
    lines.append(
        f"\nRetrieval in batches of 32 distinct pairs: t2m R@1 {r['t2m_r1']['rate']} (n {r['t2m_r1']['n']}), "
        f"m2t R@1 {r['m2t_r1']['rate']}; held-out pairs t2m R@1 {r['heldout_t2m_r1']['rate']} "
        f"(n {r['heldout_t2m_r1']['n']}); chance {r['chance']:.3f}"
    )
    if "captions" in report:
        c = report["captions"]
        lines.append(
            f"Captions: content {c['content']['rate']} (n {c['content']['n']}), side {c['side']['rate']} "
            f"(n {c['side']['n']}), one style word matching (set 2) {c['style_set2']['rate']} "
            f"(n {c['style_set2']['n']}, chance {c['style_chance']})"
        )
    if "cmu" in report:
        m = report["cmu"]
        lines.append(
            f"CMU: 'a person walks forward' ranks {m['walks_ranked_above_every_other']} of {m['walks']} walks "
            f"above all {m['others']} other clips; t2m R@1 over the human captions {m['t2m_r1_human_captions']:.2f} "
            f"(chance {m['chance']:.2f}); walk captions saying walking: "
            f"{sum(w['says_walking'] for w in m['walk_captions'])} of {len(m['walk_captions'])}"
        )
    return "\n".join(lines)
