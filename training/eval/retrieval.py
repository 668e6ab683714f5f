"""Motion-text retrieval with a LaMP model (TMR's protocols, LaMP's Table 3), and LaMP as evaluator.

Pairs are (caption, motion crop) items of a split, one random caption and crop per clip fixed by a
seed (EvalTextMotionDataset). Similarities:
- "max": cosine of the text embedding with the best of the motion's query embeddings (training's);
- "pooled": cosine with the normalised mean of the query embeddings (one vector per motion, what
  a motion library stores).
Protocols (figures are fractions in [0, 1]; MedR is a rank, 1 = first):
- full: every text against every motion of the split;
- b32:  the pairs shuffled with seed 0 and cut into batches of 32 (the last partial batch dropped);
        recall inside each batch, averaged over batches (TMR's batches-of-32 protocol).
A hit is "strict" when the retrieved item is the query's own pair, "by key" when it shares the
query's generator key (the corpus's keys/<id>.json `actions`): near-duplicate captions of one
generator make strict R@1 unreachable on our corpus.
The evaluator figures (for Stage 3) are MoMask's: R-Precision top-1/2/3 and MM-Dist in shuffled
batches of 32 over `repeats` draws of the test pairs, as [mean, 95% interval]; the distance of a
pair is sqrt(2 - 2 * similarity), which for the pooled embedding is the Euclidean distance.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

RANKS = (1, 2, 3, 5, 10)
BATCH = 32
KEYS_DIR = "keys"


def read_generator_keys(data_dir: str | Path) -> dict[str, str] | None:
    """source id -> canonical generator key (the JSON of its `actions`), or None without keys/."""
    folder = Path(data_dir) / KEYS_DIR
    if not folder.is_dir():
        return None
    keys = {}
    for path in sorted(folder.glob("*.json")):
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            actions = record["actions"]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: not a generator key file ({error})") from None
        keys[path.stem] = json.dumps(actions, sort_keys=True)
    return keys


def key_to_int(key: str) -> int:
    """A stable int64 for a generator key (identical on every process and machine)."""
    data = key.encode("utf-8")
    return zlib.crc32(data) | ((zlib.adler32(data) & 0x7FFFFFFF) << 32)


@dataclass
class PairEmbeddings:
    text: torch.Tensor  # (N, D) normalised
    motion_queries: torch.Tensor  # (N, Q, D) normalised
    motion_pooled: torch.Tensor  # (N, D) normalised
    ids: list[str]
    keys: list[str] | None  # generator key per pair

    def similarity(self, kind: str = "max") -> torch.Tensor:
        """(N texts, N motions) cosine similarities."""
        if kind == "max":
            return torch.einsum("td,mqd->tmq", self.text, self.motion_queries).amax(-1)
        if kind == "pooled":
            return self.text @ self.motion_pooled.t()
        raise ValueError(f"unknown similarity {kind!r}: use 'max' or 'pooled'")

    def subset(self, rows: Sequence[int]) -> "PairEmbeddings":
        index = torch.as_tensor(list(rows), dtype=torch.long)
        return PairEmbeddings(
            text=self.text[index],
            motion_queries=self.motion_queries[index],
            motion_pooled=self.motion_pooled[index],
            ids=[self.ids[i] for i in rows],
            keys=None if self.keys is None else [self.keys[i] for i in rows],
        )


@torch.no_grad()
def embed_pairs(
    model, encoder, dataset, device: torch.device, batch_size: int = 64, keys: dict[str, str] | None = None
) -> PairEmbeddings:
    """Embed every (caption, motion) item of `dataset` (a TextMotionDataset) with LaMP."""
    from training.data import collate_text_motion

    was_training = model.training
    model.eval()
    texts, queries, pooled, ids, pair_keys = [], [], [], [], []
    for start in range(0, len(dataset), batch_size):
        batch = collate_text_motion([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
        tokens = encoder(batch["motion"].to(device), batch["lengths"].to(device))
        motion = model.encode_motion(tokens.features, tokens.lengths)
        texts.append(model.encode_text(batch["texts"]).cpu())
        queries.append(motion.queries.cpu())
        pooled.append(motion.pooled.cpu())
        ids += batch["ids"]
        if keys is not None:
            pair_keys += [keys.get(source, source) for source in batch["source_ids"]]
    model.train(was_training)
    return PairEmbeddings(
        torch.cat(texts), torch.cat(queries), torch.cat(pooled), ids, pair_keys if keys is not None else None
    )


def _relevance(keys: list[str] | None, n: int, by_key: bool) -> torch.Tensor:
    if not by_key or keys is None:
        return torch.eye(n, dtype=torch.bool)
    codes = torch.tensor([key_to_int(k) for k in keys])
    return codes[:, None] == codes[None, :]


def first_hit_ranks(similarity: torch.Tensor, relevant: torch.Tensor) -> torch.Tensor:
    """(Nq, Nc) scores and relevance -> (Nq,) 1-based rank of the best-ranked relevant candidate."""
    order = similarity.argsort(dim=1, descending=True)
    hits = torch.gather(relevant, 1, order)
    return hits.float().argmax(dim=1) + 1


def recall_figures(ranks: torch.Tensor) -> dict[str, float]:
    figures = {f"R@{k}": float((ranks <= k).float().mean()) for k in RANKS}
    figures["MedR"] = float(ranks.float().median())
    return figures


def _both_directions(similarity: torch.Tensor, relevant: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"t2m": first_hit_ranks(similarity, relevant), "m2t": first_hit_ranks(similarity.t(), relevant.t())}


def retrieval_figures(pairs: PairEmbeddings, kind: str = "max", by_key: bool = False, seed: int = 0) -> dict:
    """{full: {t2m: {R@1..R@10, MedR}, m2t: {...}}, b32: {...}} for one similarity and hit rule."""
    n = len(pairs.ids)
    similarity = pairs.similarity(kind)
    relevant = _relevance(pairs.keys, n, by_key)
    full = {direction: recall_figures(r) for direction, r in _both_directions(similarity, relevant).items()}

    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    batches = [order[i : i + BATCH] for i in range(0, n - BATCH + 1, BATCH)]
    if not batches:  # fewer than 32 pairs: one batch of all of them
        batches = [order]
    per_direction: dict[str, list[dict[str, float]]] = {"t2m": [], "m2t": []}
    for rows in batches:
        ranks = _both_directions(similarity[rows][:, rows], relevant[rows][:, rows])
        for direction, r in ranks.items():
            per_direction[direction].append(recall_figures(r))
    b32 = {
        direction: {name: float(np.mean([f[name] for f in figures])) for name in figures[0]}
        for direction, figures in per_direction.items()
    }
    return {"full": full, "b32": b32, "pairs": n, "batches_of_32": len(batches) if n >= BATCH else 0}


def embedding_spread(pairs: PairEmbeddings) -> dict[str, float]:
    """Mean pairwise Euclidean distance of the unit-norm pooled motion and text embeddings (about
    1.41 for directions spread at random; near 0 when they crowd into a cone). The Euclidean
    metrics (FID, Diversity, MM-Dist) shrink with the motion side's spread even when cosine
    rankings survive, so a collapse shows here first."""

    def mean_pairwise(x: torch.Tensor) -> float:
        n = x.shape[0]
        return float(torch.cdist(x.float(), x.float()).sum() / max(n * (n - 1), 1))

    return {"motion_pooled": mean_pairwise(pairs.motion_pooled), "text": mean_pairwise(pairs.text)}


def evaluator_figures(draws: Sequence[PairEmbeddings], kind: str = "pooled", seed: int = 0) -> dict:
    """LaMP as evaluator on ground-truth pairs: R-Precision top-1/2/3 (strict, text -> motion,
    shuffled batches of 32) and MM-Dist, each as [mean, ci95] over the draws."""
    top = {1: [], 2: [], 3: []}
    mm_dist = []
    for repeat, pairs in enumerate(draws):
        similarity = pairs.similarity(kind)
        distance = torch.sqrt((2 - 2 * similarity).clamp(min=0))
        n = len(pairs.ids)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(seed + repeat))
        hits = {k: [] for k in top}
        for i in range(0, n - BATCH + 1, BATCH) if n >= BATCH else [0]:
            rows = order[i : i + BATCH] if n >= BATCH else order
            ranks = first_hit_ranks(-distance[rows][:, rows], torch.eye(len(rows), dtype=torch.bool))
            for k in top:
                hits[k].append(float((ranks <= k).float().mean()))
        for k in top:
            top[k].append(float(np.mean(hits[k])))
        mm_dist.append(float(distance.diagonal().mean()))

    def interval(values: list[float]) -> list[float]:
        spread = float(np.std(values)) * 1.96 / math.sqrt(len(values)) if len(values) > 1 else 0.0
        return [float(np.mean(values)), spread]

    return {
        "top1": interval(top[1]),
        "top2": interval(top[2]),
        "top3": interval(top[3]),
        "mm_dist": interval(mm_dist),
        "repeats": len(draws),
        "similarity": kind,
    }


def markdown_table(title: str, figures: dict) -> str:
    """The paper's Table 3 layout: one row per protocol, t2m then m2t R@k (in %) and MedR."""
    header = ["Protocol"] + [f"t2m R@{k}" for k in RANKS] + ["t2m MedR"] + [f"m2t R@{k}" for k in RANKS] + ["m2t MedR"]
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for protocol in ("full", "b32"):
        row = [protocol]
        for direction in ("t2m", "m2t"):
            values = figures[protocol][direction]
            row += [f"{100 * values[f'R@{k}']:.2f}" for k in RANKS] + [f"{values['MedR']:.1f}"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


@dataclass
class RetrievalReport:
    figures: dict  # the JSON written by `eval retrieval --json`

    def markdown(self) -> str:
        f = self.figures
        blocks = [markdown_table(f"Retrieval, {f['split']} split, strict, max over queries ({f['pairs']} pairs)", f)]
        if "by_key" in f:
            blocks.append(markdown_table("Hit = same generator key, max over queries", f["by_key"]))
        blocks.append(markdown_table("Strict, pooled query embedding", f["pooled"]))
        if "by_key" in f["pooled"]:
            blocks.append(markdown_table("Hit = same generator key, pooled query embedding", f["pooled"]["by_key"]))
        blocks.append(
            f"Pooled vs max t2m R@1 (full, {f['shipped_basis']}): {100 * f['pooled_r1']:.2f} vs {100 * f['max_r1']:.2f}; "
            f"shipped similarity: **{f['shipped_similarity']}**"
        )
        if "spread" in f:
            blocks.append(
                "Spread, mean pairwise distance of unit embeddings: pooled motion {:.3f}, text {:.3f}".format(
                    f["spread"]["motion_pooled"], f["spread"]["text"]
                )
            )
        e = f["evaluator"]
        blocks.append(
            "LaMP as evaluator on ground-truth pairs ({} similarity, {} repeats): R-Precision top-1/2/3 "
            "{:.3f} / {:.3f} / {:.3f}, MM-Dist {:.3f}".format(
                e["similarity"], e["repeats"], e["top1"][0], e["top2"][0], e["top3"][0], e["mm_dist"][0]
            )
        )
        if "cmu_kit14" in f:
            c = f["cmu_kit14"]
            blocks.append(
                markdown_table(f"Real clips: cmu_kit14 test ({c['pairs']} pairs, chance R@1 {c['chance']:.2f})", c)
            )
        return "\n\n".join(blocks)


def evaluate_retrieval(
    model,
    encoder,
    make_dataset: Callable[[str, int], object],
    split: str,
    device: torch.device,
    keys: dict[str, str] | None,
    repeats: int = 20,
    real_dataset=None,
    batch_size: int = 64,
) -> RetrievalReport:
    """Everything `eval retrieval` reports. `make_dataset(split, seed)` gives the fixed pairs of a
    split for one draw; `real_dataset` (optional) holds the cmu_kit14 test clips."""
    pairs = embed_pairs(model, encoder, make_dataset(split, 0), device, batch_size, keys)
    figures: dict = {"split": split}
    figures.update(retrieval_figures(pairs, "max"))
    pooled = retrieval_figures(pairs, "pooled")
    if keys is not None:
        figures["by_key"] = retrieval_figures(pairs, "max", by_key=True)
        pooled["by_key"] = retrieval_figures(pairs, "pooled", by_key=True)
    figures["pooled"] = pooled
    figures["spread"] = embedding_spread(pairs)
    # One similarity everywhere: the pooled embedding if its R@1 is within 2 points of max's.
    basis = "by_key" if keys is not None else "strict"
    max_r1 = (figures["by_key"] if keys is not None else figures)["full"]["t2m"]["R@1"]
    pooled_r1 = (pooled["by_key"] if keys is not None else pooled)["full"]["t2m"]["R@1"]
    figures.update(
        max_r1=max_r1,
        pooled_r1=pooled_r1,
        shipped_basis=basis,
        shipped_similarity="pooled" if pooled_r1 >= max_r1 - 0.02 else "max",
    )
    draws = [pairs] + [
        embed_pairs(model, encoder, make_dataset(split, seed), device, batch_size, keys) for seed in range(1, repeats)
    ]
    figures["evaluator"] = evaluator_figures(draws, figures["shipped_similarity"])
    if real_dataset is not None and len(real_dataset):
        real = embed_pairs(model, encoder, real_dataset, device, batch_size, None)
        real_figures = retrieval_figures(real, "max")
        real_figures["chance"] = 1.0 / len(real.ids)
        real_figures["pooled"] = retrieval_figures(real, "pooled")
        figures["cmu_kit14"] = real_figures
    return RetrievalReport(figures)
