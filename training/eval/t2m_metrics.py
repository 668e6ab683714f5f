"""Text-to-motion evaluation (MoMask's protocol, docs/facts.md) with LaMP as the evaluator.

Metric functions (numpy, on evaluator embeddings; a row is one item):
    r_precision(text (n, D), motion (n, D), batch=32) -> {top1, top2, top3, mm_dist}
        inside each consecutive batch of 32 (last partial batch dropped): Euclidean distances from
        each text to the batch's motions; topk = fraction whose own motion ranks within the k
        nearest (a stable argsort: on ties the lower index ranks first, where the reference's unstable
        argsort leaves the order unspecified); mm_dist = mean distance of matched pairs.
    frechet_distance(mu1, sigma1, mu2, sigma2), fid(a (n, D), b (m, D)): scipy's sqrtm with the usual
        safeguards (an eps ridge when the product is singular, the real part when the imaginary
        part is numerical noise).
    diversity(x (n, D), pairs, rng | indices=(first, second)): mean distance of the pairs
        (x[first[k]], x[second[k]]), two independent draws without replacement (`pair_indices`);
        `diversity_protocol(n)` gives the reference's count (300 pairs above 300 items, else 100) and
        whether the figure is comparable (more than 100 items).
    multimodality(x (texts, generations, D), pairs=10, rng | indices): per text, mean distance of the
        pairs of its generations (one draw of pair indices for all texts); averaged over texts.
        Refused unless generations > pairs.
    interval(values) -> [mean, 1.96 std / sqrt(n)].

`evaluate_t2m(trained, dataset, ...)` runs the protocol: per repeat r a fresh draw of the test pairs
(captions, crops, lengths: EvalTextMotionDataset seed r), shuffled, at most `max_prompts` of them;
motions are generated at the ground-truth lengths; text and motion embeddings come from the LaMP
evaluator (`encode_text`, pooled `encode_motion`). The ground-truth row's FID compares the draw with
another draw of the same split. Extra controls: R-Precision of generated motions against a shuffled
pairing of the prompts (should be chance), and the FID of a same-size random subset of the training
split against the test draw (a yardstick for the generated FID). A split of fewer than 32 pairs (a
tiny corpus) is evaluated whole without R-Precision and MM-Dist (None) rather than refused.
Diversity, per repeat, uses `diversity_protocol`'s pair count (recorded in the settings as
`diversity_pairs`, with `diversity_comparable`). MultiModality is computed once per evaluation, not
per repeat (settings `multimodality.computed`): by default the reference's 100 prompts x 30
generations, 10 pairs each (about 3,000 generations), its interval over the prompts.

LaMP-BertScore (Table 1's last column) when given a `caption_scorer` (e.g. a LaMP-M2T captioner
through training.eval.caption_metrics.lamp_bertscore): in the first repeat only (captioning costs far
more than generating), the motions generated for the prompts and the ground-truth motions are
captioned and BertScored against all captions of the prompt's clip; the figure is [mean, 95%
half-width over the prompts], under `bertscore` in the generated and ground-truth blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from scipy import linalg

BATCH = 32
FIGURES = ("top1", "top2", "top3", "fid", "mm_dist", "diversity", "multimodality")
BERTSCORE = "bertscore"  # optional: present only when a captioner scored the motions
SAMPLES = 10  # captions kept in the report for people to read
# the reference protocol's sample counts (HumanML3D / MoMask): Diversity from 300 pairs of motions
# (100 when there are 300 or fewer); MultiModality from MM_TEXTS prompts x MM_GENERATIONS generations,
# MM_PAIRS pairs of generations per prompt
DIVERSITY_PAIRS, DIVERSITY_PAIRS_SMALL = 300, 100
MM_TEXTS, MM_GENERATIONS, MM_PAIRS = 100, 30, 10
MM_SEED = 7_000_003  # seed offset of the MultiModality generations


# -- metrics (pure) --------------------------------------------------------------------------------
def euclidean_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, D), (m, D) -> (n, m) Euclidean distances."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.clip(squared, 0.0, None))


def r_precision(text: np.ndarray, motion: np.ndarray, batch: int = BATCH, top: int = 3) -> dict[str, float]:
    """R-Precision top-1..top and MM-Dist inside consecutive batches of `batch` pairs (row i of text
    and motion is a pair); a final partial batch is dropped.

    Each text ranks the batch's motions by distance with a stable argsort: on a tie the motion of the
    lower index ranks ahead, so identical motion embeddings score exactly k / batch at top-k (row i's
    own motion ranks i-th). The reference implementation (HumanML3D / MoMask utils/metrics.py,
    calculate_R_precision and calculate_top_k) ranks with np.argsort's default, unstable quicksort,
    whose order among ties is unspecified: on tied distances its figures can differ from these; on
    distinct distances the two agree."""
    text, motion = np.asarray(text), np.asarray(motion)
    if text.shape != motion.shape or text.ndim != 2:
        raise ValueError(f"text and motion embeddings must both be (n, D); got {text.shape} and {motion.shape}")
    batches = text.shape[0] // batch
    if batches == 0:
        raise ValueError(f"R-Precision needs at least {batch} pairs; got {text.shape[0]}")
    hits = np.zeros(top)
    matched = 0.0
    for b in range(batches):
        rows = slice(b * batch, (b + 1) * batch)
        distances = euclidean_distances(text[rows], motion[rows])
        own = np.diag(distances)
        order = np.argsort(distances, axis=1, kind="stable")  # ties: the lower index first
        rank = np.argmax(order == np.arange(len(own))[:, None], axis=1)  # the own motion's place
        for k in range(top):
            hits[k] += (rank <= k).sum()
        matched += own.sum()
    count = batches * batch
    figures = {f"top{k + 1}": float(hits[k] / count) for k in range(top)}
    figures["mm_dist"] = float(matched / count)
    return figures


def frechet_distance(
    mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray, eps: float = 1e-6
) -> float:
    """||mu1 - mu2||^2 + tr(sigma1 + sigma2 - 2 sqrt(sigma1 sigma2))."""
    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    sigma1, sigma2 = np.atleast_2d(sigma1).astype(np.float64), np.atleast_2d(sigma2).astype(np.float64)
    if mu1.shape != mu2.shape or sigma1.shape != sigma2.shape:
        raise ValueError("means and covariances must have matching shapes")
    diff = mu1 - mu2
    covmean = linalg.sqrtm(sigma1.dot(sigma2))
    if not np.isfinite(covmean).all():  # singular product: add a small ridge
        offset = np.eye(sigma1.shape[0]) * eps
        covmean = linalg.sqrtm((sigma1 + offset).dot(sigma2 + offset))
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3):
            raise ValueError(f"imaginary component {np.max(np.abs(covmean.imag))} in the Frechet distance")
        covmean = covmean.real
    return float(max(diff.dot(diff) + np.trace(sigma1) + np.trace(sigma2) - 2.0 * np.trace(covmean), 0.0))


def statistics(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    return x.mean(0), np.cov(x, rowvar=False)


def fid(a: np.ndarray, b: np.ndarray) -> float:
    """Frechet distance between the Gaussians fitted to two sets of embeddings (n, D), (m, D)."""
    return frechet_distance(*statistics(a), *statistics(b))


def pair_indices(count: int, pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The reference's pair draw: two independent draws of `pairs` of range(count), each without
    replacement (np.random.choice(count, pairs, replace=False) twice); pair k is (first[k], second[k])."""
    return rng.choice(count, pairs, replace=False), rng.choice(count, pairs, replace=False)


def _checked_indices(indices, count: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    first, second = (np.asarray(i, dtype=np.int64).reshape(-1) for i in indices)
    if first.shape != second.shape or first.size == 0:
        raise ValueError(
            f"{what} pair indices must be two equally long, non-empty arrays; got {first.shape} and {second.shape}"
        )
    if min(first.min(), second.min()) < 0 or max(first.max(), second.max()) >= count:
        raise ValueError(f"{what} pair indices must lie in [0, {count})")
    return first, second


def diversity_protocol(count: int) -> tuple[int, bool]:
    """(pairs, comparable) for Diversity over `count` motions, as the reference
    (calculate_diversity(x, 300 if count > 300 else 100), which asserts count > pairs): 300 pairs
    above 300 motions, else 100; with 100 motions or fewer the reference refuses, so the figure is
    computed from `count` pairs and marked not comparable."""
    pairs = DIVERSITY_PAIRS if count > DIVERSITY_PAIRS else DIVERSITY_PAIRS_SMALL
    return min(pairs, count), count > pairs


def diversity(
    x: np.ndarray,
    pairs: int | None = None,
    rng: np.random.Generator | None = None,
    *,
    indices: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """Mean distance ||x[first[k]] - x[second[k]]|| over the pairs (MoMask's calculate_diversity).

    The pairs are `indices` (first, second) when given, else drawn with `rng` by `pair_indices`:
    `pairs` of them (default: `diversity_protocol`'s count; at most the number of items)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"diversity needs (n >= 2, D) embeddings; got {x.shape}")
    if indices is None:
        if rng is None:
            raise ValueError("diversity draws its pairs with `rng`; give rng or indices")
        pairs = diversity_protocol(x.shape[0])[0] if pairs is None else min(int(pairs), x.shape[0])
        indices = pair_indices(x.shape[0], pairs, rng)
    first, second = _checked_indices(indices, x.shape[0], "diversity")
    return float(np.linalg.norm(x[first] - x[second], axis=1).mean())


def multimodality_per_text(
    x: np.ndarray,
    pairs: int = MM_PAIRS,
    rng: np.random.Generator | None = None,
    *,
    indices: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """x (texts, generations, D) -> (texts,): per text, the mean distance
    ||x[t, first[k]] - x[t, second[k]]|| over the pairs; one draw of pair indices serves every text
    (MoMask's calculate_multimodality). The pairs are `indices` when given, else `pairs` drawn with
    `rng` by `pair_indices`. Refused, as the reference asserts, unless generations > pairs."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3:
        raise ValueError(f"multimodality needs (texts, generations, D) embeddings; got {x.shape}")
    generations = x.shape[1]
    count = int(pairs) if indices is None else len(indices[0])
    if count < 1 or generations <= count:
        raise ValueError(
            f"multimodality needs more generations per text than pairs (the reference asserts "
            f"generations > pairs); got {generations} generations and {count} pairs"
        )
    if indices is None:
        if rng is None:
            raise ValueError("multimodality draws its pairs with `rng`; give rng or indices")
        indices = pair_indices(generations, count, rng)
    first, second = _checked_indices(indices, generations, "multimodality")
    return np.linalg.norm(x[:, first] - x[:, second], axis=2).mean(axis=1)


def multimodality(
    x: np.ndarray,
    pairs: int = MM_PAIRS,
    rng: np.random.Generator | None = None,
    *,
    indices: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """The mean over texts of `multimodality_per_text` (the reference's figure)."""
    return float(multimodality_per_text(x, pairs, rng, indices=indices).mean())


def interval(values: Sequence[float]) -> list[float]:
    """[mean, 95% half-width 1.96 std / sqrt(n)] (0 for one value)."""
    values = np.asarray(list(values), dtype=np.float64)
    half = 1.96 * values.std() / math.sqrt(len(values)) if len(values) > 1 else 0.0
    return [float(values.mean()), float(half)]


# -- the protocol ----------------------------------------------------------------------------------
@dataclass
class T2MReport:
    figures: dict  # {generated: {figure: [mean, ci95]}, ground_truth: {...}, controls..., settings}
    repeats: int
    prompts: int
    extra: dict = field(default_factory=dict)

    def markdown(self) -> str:
        with_bertscore = BERTSCORE in self.figures["generated"]
        columns = FIGURES + ((BERTSCORE,) if with_bertscore else ())
        header = (
            "| Methods | R-Precision Top-1 | Top-2 | Top-3 | FID | MM-Dist | Diversity | MModality |"
            + (" LaMP-BertScore |" if with_bertscore else "")
            + "\n"
            + "|---" * (len(columns) + 1)
            + "|"
        )
        rows = [header]
        settings = self.figures["settings"]
        comparable = settings.get("diversity_comparable", True)
        named = [("Real motion", "ground_truth"), ("LaMP-T2M (ours)", "generated")]
        if "generated_no_lock" in self.figures:
            named.append(("LaMP-T2M, fitted, no foot lock", "generated_no_lock"))
        for name, key in named:
            cells = []
            for figure in columns:
                value = self.figures[key].get(figure)
                mark = "†" if figure == "diversity" and not comparable and value is not None else ""
                cells.append("-" if value is None else f"{value[0]:.3f}±{value[1]:.3f}{mark}")
            rows.append(f"| {name} | " + " | ".join(cells) + " |")
        notes = [
            f"{self.repeats} repeats x {self.prompts} prompts (n = {self.repeats}; ± is the 95% interval), "
            f"evaluator: LaMP, attention {settings['attention']}, guidance {settings['guidance']}, "
            f"{settings['iterations']} iterations"
        ]
        motion = settings.get("motion")
        if motion:
            notes.append(
                "generated motion judged as users get it: fitted onto the skeleton, "
                + ("planted feet locked" if motion.get("foot_lock") else "no foot lock (--no-foot-lock)")
                + ", features computed again from the final joints"
            )
        if self.prompts < BATCH:
            notes.append(f"R-Precision and MM-Dist need batches of {BATCH} prompts: the split has {self.prompts}")
        if not comparable:
            notes.append(
                f"† Diversity from {settings.get('diversity_pairs', '?')} pairs of {self.prompts} motions: "
                f"not comparable (the reference protocol needs more than {DIVERSITY_PAIRS_SMALL} motions)"
            )
        mm = settings.get("multimodality")
        if mm:
            notes.append(
                f"MModality: computed once (not per repeat), {mm['texts']} prompts x {mm['generations']} "
                f"generations, {mm['pairs']} pairs each; ± over the prompts"
            )
        if "shuffled_prompts" in self.figures:
            s = self.figures["shuffled_prompts"]
            notes.append(f"generated motion vs shuffled prompts: top-3 {s['top3'][0]:.3f} (chance {3 / BATCH:.3f})")
        if "train_subset" in self.figures:
            notes.append(
                f"FID of a same-size random train subset vs test: {self.figures['train_subset']['fid'][0]:.3f}"
            )
        if with_bertscore:
            b = settings["bertscore"]
            notes.append(
                f"LaMP-BertScore: greedy captions of repeat 1's motions (n = {b['prompts']} prompts; ± over "
                f"the prompts), F1 x 100 against each clip's captions, {b.get('model', '?')} layer "
                f"{b.get('layer', '?')}, no baseline rescaling (not comparable to the paper's value)"
            )
        effect = self.figures.get("foot_lock_effect")
        if effect:
            parts = [
                f"{label} {effect[name][0]:+.4f}±{effect[name][1]:.4f}"
                for name, label in (("fid", "FID"), ("top1", "top-1"), ("top3", "top-3"))
                if effect.get(name)
            ]
            rise = f" (FID {effect['fid_relative']:+.1%})" if effect.get("fid_relative") is not None else ""
            verdict = {True: "meets", False: "FAILS", None: "one repeat, no interval: no verdict on"}[effect["passes"]]
            notes.append(
                f"foot lock - no lock, paired over the repeats: {', '.join(parts)}{rise}; "
                f"{verdict} the criterion ({effect['criterion']})"
            )
        return "\n".join(rows) + "\n\n" + "\n".join(notes) + self._plausibility_markdown()

    def _plausibility_markdown(self) -> str:
        from backend.motion.plausibility import KEYS

        named = [
            (label, key)
            for label, key in PLAUSIBILITY_ROWS
            if key in self.figures and self.figures[key].get("foot_sliding") is not None
        ]
        if not named:
            return ""
        lines = [
            "",
            "",
            "| Plausibility | " + " | ".join(PLAUSIBILITY_HEADERS[k] for k in KEYS) + " |",
            "|---" * (len(KEYS) + 1) + "|",
        ]
        for label, key in named:
            row = self.figures[key]
            lines.append(
                f"| {label} | "
                + " | ".join(
                    "-" if row.get(k) is None or row[k][0] is None else f"{row[k][0]:.4g}±{row[k][1]:.2g}" for k in KEYS
                )
                + " |"
            )
        settings = self.figures["settings"].get("plausibility", {})
        lines += [
            "",
            f"plausibility of repeat 1's clips at their own lengths (n = {settings.get('clips', '?')}; "
            f"real CMU n = {settings.get('real_cmu', 0)}), ± over the clips",
        ]
        return "\n".join(lines)


# the rows with plausibility figures, in the order tables show them, and the columns' headers
PLAUSIBILITY_ROWS = (
    ("Real motion", "ground_truth"),
    ("Real CMU clips", "real_cmu"),
    ("LaMP-T2M (ours)", "generated"),
    ("LaMP-T2M, fitted, no foot lock", "generated_no_lock"),
)
PLAUSIBILITY_HEADERS = {
    "foot_sliding": "foot sliding (m/s)",
    "foot_skating": "foot skating",
    "penetration_cm": "penetration (cm)",
    "floating_cm": "floating (cm)",
    "jitter": "jitter (m/s³)",
    "bone_cv": "bone CV",
}


def _batches(items: list, size: int):
    for start in range(0, len(items), size):
        yield items[start : start + size]


def draw(source, draw_seed: int, count: int) -> list[dict]:
    """One repeat's prompts: `count` items of the dataset's draw `source.with_seed(draw_seed)`, in a
    seeded shuffled order."""
    items = source.with_seed(draw_seed)
    order = np.random.default_rng(draw_seed).permutation(len(items))[:count]
    return [items[int(i)] for i in order]


def generation_seeds(draw_seed: int, batch_index: int, count: int) -> list[int]:
    """The sampling seed of each prompt of batch `batch_index` (of BATCH prompts) in the repeat drawn
    with `draw_seed`: distinct across prompts and repeats, fixed across reruns."""
    return [1_000_003 * draw_seed + batch_index * BATCH + i for i in range(count)]


def pooled_motion_embedding(lamp, motion: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """Normalised features (B, T, D) with `frames` (B,) real -> LaMP's pooled motion embeddings (B, E)."""
    device = next(lamp.model.parameters()).device
    tokens = lamp.encoder(motion.to(device=device, dtype=torch.float32), frames.to(device))
    return lamp.model.encode_motion(tokens.features, tokens.lengths).pooled


class FinishedBatch(NamedTuple):
    motion: torch.Tensor  # (B, T, D) float32 normalised features of the finished joints, zero after each length
    frames: torch.Tensor  # (B,) frames per sample (as decoded)
    joints: list[np.ndarray]  # per sample (frames, J, 3) float32: what users get
    contacts: list[np.ndarray]  # per sample (frames, 4) the foot-contact channels of the finished features


def finish_generated(
    generated, normalizer, skeleton: str = "t2m", *, foot_lock: bool = True, fps: float | None = None
) -> FinishedBatch:
    """Decoded motion -> what users get, as features the evaluator embeds: the engine's path, sample
    by sample. `generated` is a backend.generation.GeneratedMotion (normalised features (B, T, D),
    zero after each sample's `frames`); each sample is cut to its frames, un-normalised and
    recovered to joints (`to_clips`: T feature rows give T joint frames), finished
    (`finish_motion`: fitted onto the skeleton's bone lengths, then with `foot_lock` its planted
    feet locked on the decoded contact channels), and its features computed again from the final
    joints (`features_of`: the joints continued by one frame at their last velocity, so T joint
    frames give T feature rows again, the token count x 4 that the decoder gave), normalised."""
    from backend.generation import decoded_contacts, features_of, finish_motion, to_clips
    from backend.motion.features import feature_layout
    from backend.motion.skeleton import get_skeleton

    skel = get_skeleton(skeleton)
    fps = skel.fps if fps is None else float(fps)
    contacts_slice = feature_layout(skel).foot_contacts
    motion = torch.zeros(generated.motion.shape, dtype=torch.float32)
    joints_out, contacts_out = [], []
    for row, (features, joints) in enumerate(to_clips(generated, normalizer, skel.name)):
        finished = finish_motion(
            joints, decoded_contacts(features, skel.name), foot_lock=foot_lock, skeleton=skel.name, fps=fps
        )
        recomputed = features_of(finished.joints, skel.name)
        if len(recomputed) != len(features):  # the bookkeeping every figure relies on
            raise AssertionError(f"finished features have {len(recomputed)} rows for {len(features)} decoded ones")
        motion[row, : len(recomputed)] = torch.from_numpy(normalizer.normalize(recomputed).astype(np.float32))
        joints_out.append(finished.joints)
        contacts_out.append(recomputed[:, contacts_slice].astype(np.float32))
    return FinishedBatch(
        motion=motion.to(generated.motion.device), frames=generated.frames, joints=joints_out, contacts=contacts_out
    )


def recovered_clips(
    motion: torch.Tensor, frames: torch.Tensor, normalizer, skeleton: str = "t2m"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per row of normalised features (B, T, D) with `frames` (B,) real: (joints (frames, J, 3) recovered
    from its features, its foot-contact channels (frames, 4)); for the plausibility of real motion
    (a data set's new_joints are recovered from its new_joint_vecs the same way)."""
    from backend.motion.features import feature_layout, joints_from_features

    contacts_slice = feature_layout(skeleton).foot_contacts
    rows = motion.float().cpu().numpy()
    out = []
    for row, count in zip(rows, frames.tolist()):
        features = normalizer.denormalize(row[:count].astype(np.float64))
        out.append((joints_from_features(features, skeleton), features[:, contacts_slice]))
    return out


def paired_difference(first: Sequence[float], second: Sequence[float]) -> list[float]:
    """[mean, 95% half-width] over repeats of first[r] - second[r] (`interval` of the differences)."""
    if len(first) != len(second) or not len(first):
        raise ValueError(f"paired figures need as many values each; got {len(first)} and {len(second)}")
    return interval([a - b for a, b in zip(first, second)])


FOOT_LOCK_FID_RISE = 0.10  # the criterion: with the lock FID may rise by at most 10% ...
FOOT_LOCK_CRITERION = (
    "with the foot lock, FID and R-Precision top-3 are not worse beyond noise: the 95% interval of "
    "the paired difference (lock - no lock, over repeats) includes 0 (or lies on the better side), "
    f"or FID rises by at most {FOOT_LOCK_FID_RISE:.0%}"
)
FOOT_LOCK_JUDGED = ("fid", "top3")  # the figures the criterion judges; top-1 is reported beside them


def foot_lock_effect(with_lock: dict[str, list[float]], without: dict[str, list[float]]) -> dict:
    """The paired differences (lock - no lock) of FID, top-1 and top-3 over the same repeats (same
    prompts, same seeds), each with `<name>_not_worse`, and `passes`: whether FID and top-3 meet
    FOOT_LOCK_CRITERION (None with one repeat: no interval). `per_repeat` keeps both rows' values."""
    effect: dict = {
        "difference": "with lock - without, per repeat",
        "criterion": FOOT_LOCK_CRITERION,
        "judged": list(FOOT_LOCK_JUDGED),
        "per_repeat": {},
    }
    verdicts = []
    for name in ("fid", "top1", "top3"):
        if not with_lock.get(name):
            effect[name] = None
            continue
        effect["per_repeat"][name] = {"lock": list(with_lock[name]), "no_lock": list(without[name])}
        mean, half = effect[name] = paired_difference(with_lock[name], without[name])
        if name == "fid":
            base = float(np.mean(without[name]))
            rise = mean / base if base > 0 else (0.0 if mean <= 0 else math.inf)
            effect["fid_relative"] = float(rise)
            ok = mean - half <= 0.0 or rise <= FOOT_LOCK_FID_RISE
        else:
            ok = mean + half >= 0.0  # a higher top-k is better
        effect[f"{name}_not_worse"] = bool(ok)
        if name in FOOT_LOCK_JUDGED:
            verdicts.append(ok)
    repeats = len(with_lock.get("fid") or [])
    # one repeat has no interval: no verdict on noise
    effect["passes"] = bool(all(verdicts)) if repeats > 1 else None
    effect["repeats"] = repeats
    return effect


@torch.no_grad()
def evaluate_t2m(
    trained,
    dataset,
    train_dataset=None,
    *,
    repeats: int = 20,
    max_prompts: int | None = None,
    guidance: float | None = None,
    iterations: int | None = None,
    attention: str | None = None,
    mm_texts: int = MM_TEXTS,
    mm_generations: int = MM_GENERATIONS,
    mm_pairs: int = MM_PAIRS,
    seed: int = 0,
    foot_lock: bool = True,
    compare_foot_lock: bool = False,
    real_clips: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    caption_scorer: Callable | None = None,
    caption_settings: dict | None = None,
    evaluator=None,
    progress: Callable[[str], None] | None = None,
) -> T2MReport:
    """MoMask's protocol with `trained` (training.stages.t2m.TrainedT2M); `dataset` an
    EvalTextMotionDataset of the test split (`with_seed` gives each repeat's draw).

    Generated motion is judged as users get it (`finish_generated`): decoded, recovered to joints,
    fitted onto the skeleton, with `foot_lock` its planted feet locked, and its features computed
    again from those joints before the evaluator embeds them (every figure: FID, R-Precision,
    MM-Dist, Diversity, MultiModality, LaMP-BertScore). `compare_foot_lock` (needs foot_lock) also
    judges the same generations (same prompts, same seeds) fitted only, as `generated_no_lock`, and
    adds `foot_lock_effect`: the paired differences over repeats (`foot_lock_effect`).

    Plausibility (backend.motion.plausibility, t2m skeleton only) of the first repeat's clips, each
    at its own length: the generated joints as finished (and fitted only, when compared), the
    ground-truth crops' joints recovered from their features, and `real_clips` [(joints (T, 22, 3),
    contacts (T, 4) or (T-1, 4))] as the `real_cmu` row; [mean, 95% half-width over the clips] under
    the plausibility keys of each row.

    `caption_scorer(motion (B, T, D) normalised with trained.lamp.normalizer, frames (B,),
    references list[list[str]])` returns an object with `scores` (B,) (LaMP-BertScore per motion,
    NaN where it has no reference) and `captions`; given, the report gains `bertscore` (see the
    module's docstring); `caption_settings` are recorded beside it.

    `evaluator` (a TrainedLamp on the same VQ run; default the T2M run's own LaMP) embeds texts and
    motions: one fixed evaluator compares T2M models conditioned on different LaMP models (Table 5).

    MultiModality (the reference's counts by default): once per evaluation, not per repeat, over the
    first `mm_texts` prompts (all, when the split has fewer) of the split's draw with `seed`, each
    generated `mm_generations` times; `mm_pairs` pairs of generations per prompt (`multimodality`);
    the figure's interval is over the prompts. `mm_texts=0` (or `mm_generations=0`) leaves it out;
    otherwise mm_generations > mm_pairs >= 1 is required (ValueError before anything is generated)."""
    from backend.generation import GeneratedMotion, generate_features
    from backend.motion.plausibility import KEYS as PLAUSIBILITY_KEYS
    from backend.motion.plausibility import plausibility, summarise
    from backend.motion.skeleton import get_skeleton
    from training.data import collate_text_motion

    if compare_foot_lock and not foot_lock:
        raise ValueError("compare_foot_lock judges the motion with and without the foot lock: it needs foot_lock")
    model, vqvae = trained.model, trained.vqvae
    lamp = trained.lamp if evaluator is None else evaluator
    if evaluator is not None and not (
        np.array_equal(evaluator.normalizer.mean, trained.lamp.normalizer.mean)
        and np.array_equal(evaluator.normalizer.std, trained.lamp.normalizer.std)
    ):
        raise ValueError("the evaluator normalises motion differently from the T2M run: it must sit on the same VQ run")
    with_mm = mm_texts > 0 and mm_generations > 0
    if with_mm and not 1 <= mm_pairs < mm_generations:
        raise ValueError(
            f"MultiModality draws {mm_pairs} pairs from each prompt's {mm_generations} generations "
            f"without replacement: it needs more generations than pairs (and at least 1 pair); "
            f"raise mm_generations or lower mm_pairs, or set mm_texts to 0 to leave it out"
        )
    downsample = vqvae.config.downsample
    say = progress or (lambda message: None)
    skeleton = get_skeleton((getattr(trained, "config", None) or {}).get("data", {}).get("skeleton", "t2m"))
    normalizer = trained.lamp.normalizer
    with_plausibility = skeleton.name == "t2m"  # the measures know the t2m skeleton only
    # (row, foot lock) of each way the generations are finished; the first is `generated`
    variants = [("generated", foot_lock)] + ([("generated_no_lock", False)] if compare_foot_lock else [])

    def embed_motion(motion: torch.Tensor, frames: torch.Tensor) -> np.ndarray:
        return pooled_motion_embedding(lamp, motion, frames).float().cpu().numpy()

    def embed_text(texts: list[str]) -> np.ndarray:
        return lamp.model.encode_text(texts).float().cpu().numpy()

    generation_models = trained.generation_models  # a property

    def decode(texts: list[str], tokens: torch.Tensor, seeds: list[int]) -> GeneratedMotion:
        """The path users' generations take (backend.generation), so the figures are of their samples."""
        frames = (tokens.cpu() * downsample).tolist()
        decoded = generate_features(
            generation_models, texts, frames, seeds, guidance=guidance, iterations=iterations, attention=attention
        )
        return decoded._replace(frames=decoded.frames.cpu())

    def generate(texts: list[str], tokens: torch.Tensor, seeds: list[int]) -> dict[str, FinishedBatch]:
        """Each variant's finished motion of one generation per prompt (decoded once)."""
        decoded = decode(texts, tokens, seeds)
        return {
            key: finish_generated(decoded, normalizer, skeleton.name, foot_lock=lock, fps=skeleton.fps)
            for key, lock in variants
        }

    def plausibility_of(clips) -> list[dict]:
        return [plausibility(joints, contacts, skeleton.fps) for joints, contacts in clips]

    available = len(dataset)
    prompts = available if max_prompts is None else min(available, max_prompts)
    # R-Precision and MM-Dist need whole batches of 32; a smaller split (a tiny corpus) still gets
    # FID, Diversity, Multimodality and LaMP-BertScore, with those figures left out (None)
    with_batches = prompts >= BATCH
    if with_batches:
        prompts -= prompts % BATCH
    elif prompts < 2:
        raise ValueError(
            f"the evaluation split has {available} pairs; at least 2 are needed "
            f"(and {BATCH} for R-Precision and MM-Dist)"
        )
    diversity_pairs, diversity_comparable = diversity_protocol(prompts)
    rows = [key for key, _ in variants] + ["ground_truth", "shuffled_prompts", "train_subset"]
    per_repeat: dict[str, dict[str, list[float]]] = {key: {name: [] for name in FIGURES} for key in rows}
    references_of = {clip.id: [caption.text for caption in clip.captions] for clip in dataset.clips}
    bertscores: dict[str, list[float]] = {"generated": [], "ground_truth": []}
    caption_samples: list[dict] = []
    plausibilities: dict[str, list[dict]] = {key: [] for key in [key for key, _ in variants] + ["ground_truth"]}
    for r in range(repeats):
        draw_seed = seed + r
        items = draw(dataset, draw_seed, prompts)
        texts_all, gt_all, text_emb_all = [], [], []
        gen_all: dict[str, list[np.ndarray]] = {key: [] for key, _ in variants}
        for index, chunk in enumerate(_batches(items, BATCH)):
            batch = collate_text_motion(chunk)
            texts = batch["texts"]
            tokens = batch["lengths"] // downsample
            seeds = generation_seeds(draw_seed, index, len(texts))
            texts_all += texts
            text_emb_all.append(embed_text(texts))
            gt_all.append(embed_motion(batch["motion"], batch["lengths"]))
            finished = generate(texts, tokens, seeds)
            for key, _ in variants:
                gen_all[key].append(embed_motion(finished[key].motion, finished[key].frames))
            if r == 0 and with_plausibility:  # each clip at its own length
                for key, _ in variants:
                    plausibilities[key] += plausibility_of(zip(finished[key].joints, finished[key].contacts))
                plausibilities["ground_truth"] += plausibility_of(
                    recovered_clips(batch["motion"], batch["lengths"], normalizer, skeleton.name)
                )
            if caption_scorer is not None and r == 0:
                motion = finished["generated"]
                references = [references_of[clip_id] for clip_id in batch["ids"]]
                generated = caption_scorer(motion.motion, motion.frames, references)
                real = caption_scorer(batch["motion"], batch["lengths"], references)
                bertscores["generated"] += [float(x) for x in generated.scores]
                bertscores["ground_truth"] += [float(x) for x in real.scores]
                room = max(0, SAMPLES - len(caption_samples))
                caption_samples += [
                    {"id": clip_id, "prompt": text, "generated": g, "ground_truth": t}
                    for clip_id, text, g, t in zip(batch["ids"], texts, generated.captions, real.captions)
                ][:room]
                say(f"LaMP-BertScore: {len(bertscores['generated'])}/{prompts} prompts captioned")
        text_emb, gt = np.concatenate(text_emb_all), np.concatenate(gt_all)
        gens = {key: np.concatenate(value) for key, value in gen_all.items()}
        rng = np.random.default_rng(draw_seed)
        other = collate_text_motion(draw(dataset, draw_seed + 7919, prompts))
        other_gt = np.concatenate(
            [
                embed_motion(other["motion"][i : i + BATCH], other["lengths"][i : i + BATCH])
                for i in range(0, prompts, BATCH)
            ]
        )
        # Diversity's pairs: one draw for the generations, shared by their variants (paired), then the
        # ground truth's (the draws of an evaluation without variants, in the same order)
        generated_pairs = pair_indices(prompts, diversity_pairs, rng)
        judged = [(key, gens[key], gt, generated_pairs) for key, _ in variants]
        judged.append(("ground_truth", gt, other_gt, pair_indices(prompts, diversity_pairs, rng)))
        for key, motion, reference, pairs in judged:
            figures = r_precision(text_emb, motion) if with_batches else {}
            figures["fid"] = fid(motion, reference)
            figures["diversity"] = diversity(motion, indices=pairs)
            for name, value in figures.items():
                per_repeat[key][name].append(value)
        if with_batches:  # the pairing shifted by one inside every batch: each motion faces another prompt
            shifted = np.roll(text_emb.reshape(-1, BATCH, text_emb.shape[1]), 1, axis=1).reshape(text_emb.shape)
            for name, value in r_precision(shifted, gens["generated"]).items():
                per_repeat["shuffled_prompts"][name].append(value)
        if train_dataset is not None and len(train_dataset) >= prompts:
            train = collate_text_motion(draw(train_dataset, draw_seed, prompts))
            train_emb = np.concatenate(
                [
                    embed_motion(train["motion"][i : i + BATCH], train["lengths"][i : i + BATCH])
                    for i in range(0, prompts, BATCH)
                ]
            )
            per_repeat["train_subset"]["fid"].append(fid(train_emb, gt))
        message = []
        for key, _ in variants:
            top3 = f"top-3 {per_repeat[key]['top3'][-1]:.3f}, " if with_batches else ""
            message.append(f"{key.replace('_', ' ')} {top3}FID {per_repeat[key]['fid'][-1]:.3f}")
        say(f"repeat {r + 1}/{repeats}: " + "; ".join(message))

    mm_per_text: dict[str, np.ndarray] = {}
    if with_mm:  # once per evaluation (MoMask's loop recomputes it in every repeat)
        chosen = draw(dataset, seed, min(mm_texts, available))
        stride = max(1009, len(chosen))
        embeddings: dict[str, list[np.ndarray]] = {key: [] for key, _ in variants}
        for index, chunk in enumerate(_batches(chosen, BATCH)):
            batch = collate_text_motion(chunk)
            tokens = batch["lengths"] // downsample
            rows_of: dict[str, list[np.ndarray]] = {key: [] for key, _ in variants}
            for g in range(mm_generations):
                seeds = [MM_SEED * (seed + 1) + stride * g + index * BATCH + i for i in range(len(chunk))]
                for key, motion in generate(batch["texts"], tokens, seeds).items():
                    rows_of[key].append(embed_motion(motion.motion, motion.frames))
            for key, value in rows_of.items():
                embeddings[key].append(np.stack(value, axis=1))
            say(
                f"MultiModality: {min((index + 1) * BATCH, len(chosen))}/{len(chosen)} prompts x "
                f"{mm_generations} generations"
            )
        for key, value in embeddings.items():  # the same pair draw for every variant
            mm_per_text[key] = multimodality_per_text(np.concatenate(value), mm_pairs, np.random.default_rng([seed, 2]))

    figures: dict = {}
    for key, values in per_repeat.items():
        block = {name: interval(v) for name, v in values.items() if v}
        if key in ("generated", "generated_no_lock", "ground_truth"):
            block = {name: block.get(name) for name in FIGURES}
            if caption_scorer is not None and key in bertscores:
                scored = [x for x in bertscores[key] if not math.isnan(x)]
                block[BERTSCORE] = interval(scored) if scored else None
        if block:
            figures[key] = block
    for key, value in mm_per_text.items():
        figures[key]["multimodality"] = interval(value)
    real = list(real_clips or []) if with_plausibility else []
    if with_plausibility:
        for key, values in plausibilities.items():
            figures[key].update(summarise(values))
        if real:
            figures["real_cmu"] = summarise(plausibility_of(real))
    if compare_foot_lock:
        figures["foot_lock_effect"] = foot_lock_effect(per_repeat["generated"], per_repeat["generated_no_lock"])
    config = model.config
    figures["settings"] = {
        "repeats": repeats,
        "prompts": prompts,
        "batch": BATCH,
        "evaluator": "lamp" if evaluator is None else str(getattr(evaluator, "weights", "lamp")),
        "guidance": config.guidance if guidance is None else guidance,
        "iterations": config.iterations if iterations is None else iterations,
        "attention": config.inference_attention if attention is None else attention,
        "mm_texts": mm_texts,
        "mm_generations": mm_generations,
        "mm_pairs": mm_pairs,
        "diversity_pairs": diversity_pairs,
        "diversity_comparable": diversity_comparable,
        "motion": {
            "finished": "as users get it: decoded, recovered to joints, fitted onto the skeleton"
            + (", planted feet locked" if foot_lock else " (no foot lock)")
            + ", features computed again from the final joints (backend.generation.finish_motion, "
            "features_of)",
            "foot_lock": bool(foot_lock),
            "compare_foot_lock": bool(compare_foot_lock),
            "skeleton": skeleton.name,
        },
    }
    if with_plausibility:
        figures["settings"]["plausibility"] = {
            "keys": list(PLAUSIBILITY_KEYS),
            "repeat": 1,
            "clips": len(plausibilities["ground_truth"]),
            "lengths": "each clip at its own length (generated: the prompt's ground-truth length)",
            "ground_truth": "joints recovered from the test crops' features",
            "interval": "over the clips",
            **({"real_cmu": len(real)} if real else {}),
        }
    if mm_per_text:
        figures["settings"]["multimodality"] = {
            "computed": "once per evaluation",
            "texts": len(mm_per_text["generated"]),
            "generations": mm_generations,
            "pairs": mm_pairs,
            "interval": "over the texts",
        }
    if caption_scorer is not None:
        figures["settings"]["bertscore"] = {
            **(caption_settings or {}),
            "repeat": 1,
            "prompts": len(bertscores["generated"]),
            "scored": sum(not math.isnan(x) for x in bertscores["generated"]),
            "decoding": "greedy",
            "interval": "over the prompts of one repeat",
            "units": "F1 x 100",
            "samples": caption_samples,
        }
    return T2MReport(figures=figures, repeats=repeats, prompts=prompts)


SAMPLE_SEED_STRIDE = 100_000  # seed offset of a prompt's k-th sample in `caption_check_rates`


def lamp_match(lamp, motion: torch.Tensor, frames: torch.Tensor, texts: Sequence[str]) -> np.ndarray:
    """Per row, the cosine of LaMP's pooled motion embedding of motion (B, T, D) (normalised
    features, `frames` (B,) real) to its text's: the score generation ranks samples by
    (backend.service.engine, `rank`)."""
    pooled = pooled_motion_embedding(lamp, motion, frames)
    return (pooled * lamp.model.encode_text(list(texts)).to(pooled.dtype)).sum(dim=-1).float().cpu().numpy()


@torch.no_grad()
def caption_check_rates(
    trained, reader, source_ids: Sequence[str], *, seed: int = 0, batch_size: int = 32, samples: int = 1, **options
) -> dict:
    """Generate each listed clip's first caption at the clip's length, recover joints and judge the
    motion with the caption checkers; the same for the real clip as reference. Captions the grammar
    does not read are counted apart. Single actions and compositions (several clauses) are reported
    separately: {single: {generated, ground_truth, n}, composition: {...}, not_applicable}.

    With `samples` K > 1 each prompt also gets K - 1 more samples (seeds `SAMPLE_SEED_STRIDE` apart;
    the first is the one `generated` judges), and each kind adds `ranked`, the rate of the sample
    LaMP matches best to the prompt (`lamp_match`, as generation with `rank` orders them), and
    `any_sample`, the rate at which one of the K passes."""
    from backend.motion.features import joints_from_features
    from training.eval.caption_checks import check_caption, parse_caption
    from training.stages.t2m import generate_motion

    if int(samples) < 1:
        raise ValueError(f"samples must be >= 1; got {samples}")
    samples = int(samples)
    wanted = set(source_ids)
    max_frames = trained.model.config.max_tokens * trained.vqvae.config.downsample
    jobs = []
    for split in [name for name in ("test", "val", "train") if name in reader.available_splits()]:
        for clip in reader.clips(split, captions=True):
            if clip.source_id in wanted and not clip.is_subclip and clip.captions:
                jobs.append((clip, clip.captions[0].text, min(clip.length - clip.length % 4, max_frames)))
                wanted.discard(clip.source_id)
    skeleton = reader.skeleton
    normalizer = trained.lamp.normalizer
    figures = ("generated", "ground_truth") + (("ranked", "any_sample") if samples > 1 else ())
    counts = {kind: {**dict.fromkeys(figures, 0), "n": 0} for kind in ("single", "composition")}
    not_applicable = 0
    for start in range(0, len(jobs), batch_size):
        chunk = jobs[start : start + batch_size]
        texts = [text for _, text, _ in chunk] * samples  # row k * len(chunk) + i: sample k of prompt i
        frames = [length for _, _, length in chunk] * samples
        seeds = [seed + start + i + k * SAMPLE_SEED_STRIDE for k in range(samples) for i in range(len(chunk))]
        out = generate_motion(trained, texts, frames, seeds, **options)
        motion = out.motion.float().cpu().numpy()
        match = (
            lamp_match(trained.lamp, out.motion, out.frames, texts).reshape(samples, len(chunk))
            if samples > 1
            else None
        )
        for row, (clip, text, length) in enumerate(chunk):
            claims = parse_caption(text)
            if not claims:
                not_applicable += 1
                continue
            kind = "single" if len(claims) == 1 else "composition"
            passed = [
                check_caption(
                    joints_from_features(normalizer.denormalize(motion[k * len(chunk) + row, :length]), skeleton),
                    text,
                    skeleton,
                ).passed
                for k in range(samples)
            ]
            real = reader.joints(clip)[:length]
            counts[kind]["n"] += 1
            counts[kind]["generated"] += int(passed[0])
            counts[kind]["ground_truth"] += int(check_caption(real, text, skeleton).passed)
            if match is not None:
                counts[kind]["ranked"] += int(passed[int(np.argmax(match[:, row]))])  # ties: the earlier sample
                counts[kind]["any_sample"] += int(any(passed))
    rates = {
        kind: {**{name: c[name] / c["n"] if c["n"] else None for name in figures}, "n": c["n"]}
        for kind, c in counts.items()
    }
    rates["samples"] = samples
    rates["not_applicable"] = not_applicable
    rates["missing"] = sorted(wanted)
    return rates
