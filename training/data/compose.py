"""Synthetic compositions for the text-motion stages (beyond the paper): two training clips played one
after the other, captioned as a sequence ("A, then B").

HumanML3D's features describe each frame relative to the body (root velocities in its own heading,
joints relative to the root), so the frames of two clips can follow each other: the second clip
starts where and facing where the first ended. What this teaches is that any action may follow any
other. The corpus holds out some orders of actions from train (heldout.json); a model trained only
on the orders it saw tends to caption or generate a seen order for an unseen one. Compositions
never form a held-out order: given the clips' action families (the corpus's generator keys), a
pair is drawn again when its sequence of families is forbidden, repeats a family back to back, has
more than `max_actions` actions or starts or ends with standing still (the corpus's own rules).
Without keys (HumanML3D, KIT-ML) any two clips may be composed.

    draw_compositions(clips, count, seed, max_frames, families=None, forbidden=()) -> list[Composition]
    join_captions(first, second, connective) -> str
    composition_features(reader, composition) -> (first_frames + second_frames, D) raw features
    composition_captions(composition, count) -> up to `count` joined captions
    ComposedTextMotionDataset(reader, "train", compositions=N, ...)   TextMotionDataset + N compositions
    composition_rules(data_dir) -> (families of each source id, forbidden orders) or (None, ())
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from training.data.datasets import UNIT_LENGTH, TextMotionDataset
from training.data.humanml3d import Clip, HumanML3DReader
from training.data.tempo import draw_retimings, retimed_features

CONNECTIVES = (", then ", " and then ", ". after that, ")
# A caption's singular subject, dropped from the second clause after ", then" / " and then" (a
# plural "they" keeps its own verb form, so such a caption is joined with ". after that, ").
_SUBJECT = re.compile(r"^(?:(?:a|the)\s+(?:person|man|woman|human|figure|guy|lady)|someone|somebody|he|she)\s+")
NEVER_AT_ENDS = ("stand",)  # as the corpus: a composition does not start or end standing still


@dataclass(frozen=True)
class Composition:
    """Clip `first` (its first `first_frames` frames) then clip `second` (`second_frames`), each a
    multiple of 4; `connective` joins their captions."""

    first: Clip
    second: Clip
    first_frames: int
    second_frames: int
    connective: str

    @property
    def length(self) -> int:
        return self.first_frames + self.second_frames


def join_captions(first: str, second: str, connective: str) -> str:
    """ "a person walks." + "a person waves." -> "a person walks, then waves." (", then", " and
    then"), or "a person walks. after that, a person waves." (". after that, ", the subject kept).
    A second caption whose subject is not a plain one ("after turning, a man ...") is always joined
    with ". after that, "."""
    head = " ".join(first.strip().split()).rstrip(" .")
    tail = " ".join(second.strip().split()).rstrip(" .")
    if not head or not tail:
        raise ValueError("cannot join an empty caption")
    tail = tail[0].lower() + tail[1:]
    if connective != ". after that, ":
        stripped = _SUBJECT.sub("", tail, count=1)
        if stripped != tail:
            return f"{head}{connective}{stripped}."
        connective = ". after that, "
    return f"{head}{connective}{tail}."


def _allowed(sequence: tuple[str, ...], forbidden: set[tuple[str, ...]], max_actions: int) -> bool:
    if len(sequence) > max_actions or sequence in forbidden:
        return False
    if any(a == b for a, b in zip(sequence, sequence[1:])):
        return False
    return sequence[0] not in NEVER_AT_ENDS and sequence[-1] not in NEVER_AT_ENDS


def draw_compositions(
    clips: Sequence[Clip],
    count: int,
    seed: int,
    max_frames: int,
    families: dict[str, tuple[str, ...]] | None = None,
    forbidden: Sequence[Sequence[str]] = (),
    max_actions: int = 3,
    tries: int = 50,
) -> list[Composition]:
    """`count` compositions of two different whole clips with captions, together at most
    `max_frames` frames; with `families` (source id -> its action families) only allowed orders
    (see the module docstring). Deterministic for `seed`."""
    if count < 0:
        raise ValueError(f"compositions must be >= 0, got {count}")
    if max_frames < 2 * UNIT_LENGTH or max_frames % UNIT_LENGTH:
        raise ValueError(f"max_frames must be a multiple of {UNIT_LENGTH} of at least {2 * UNIT_LENGTH}")
    usable = [
        clip
        for clip in clips
        if clip.captions
        and not clip.is_subclip
        and UNIT_LENGTH <= clip.length - clip.length % UNIT_LENGTH <= max_frames - UNIT_LENGTH
        and (families is None or clip.source_id in families)
    ]
    if count and len(usable) < 2:
        raise ValueError("compositions need at least two whole captioned clips that fit max_frames together")
    forbidden_set = {tuple(order) for order in forbidden}
    frames = np.array([clip.length - clip.length % UNIT_LENGTH for clip in usable])
    rng = np.random.default_rng([seed, 0xC0])
    out: list[Composition] = []
    for _ in range(count):
        for _ in range(tries):
            i = int(rng.integers(len(usable)))
            room = max_frames - frames[i]
            partners = np.flatnonzero((frames <= room) & (np.arange(len(usable)) != i))
            if not len(partners):
                continue
            j = int(partners[rng.integers(len(partners))])
            if families is not None and not _allowed(
                families[usable[i].source_id] + families[usable[j].source_id], forbidden_set, max_actions
            ):
                continue
            out.append(
                Composition(
                    usable[i],
                    usable[j],
                    int(frames[i]),
                    int(frames[j]),
                    CONNECTIVES[int(rng.integers(len(CONNECTIVES)))],
                )
            )
            break
        else:
            raise ValueError(f"no allowed composition found in {tries} draws: too few clips or too many rules")
    return out


def composition_features(reader: HumanML3DReader, composition: Composition) -> np.ndarray:
    """The two clips' raw (unnormalised) feature frames one after the other."""
    return np.concatenate(
        [
            reader.features(composition.first)[: composition.first_frames],
            reader.features(composition.second)[: composition.second_frames],
        ]
    )


def composition_captions(composition: Composition, count: int) -> list[str]:
    """Up to `count` captions: the i-th caption of each clip joined, for i = 0, 1, ..."""
    pairs = zip(composition.first.captions, composition.second.captions)
    return [join_captions(a.text, b.text, composition.connective) for a, b in list(pairs)[:count]]


def composition_rules(data_dir: str | Path) -> tuple[dict[str, tuple[str, ...]] | None, list[tuple[str, ...]]]:
    """(source id -> action families, from <data>/keys) and the held-out orders (<data>/heldout.json);
    (None, []) for a dataset without generator keys."""
    from training.eval.retrieval import read_generator_keys

    keys = read_generator_keys(data_dir)
    if keys is None:
        return None, []
    families = {source: tuple(action["family"] for action in json.loads(actions)) for source, actions in keys.items()}
    held = Path(data_dir) / "heldout.json"
    orders: list[tuple[str, ...]] = []
    if held.is_file():
        try:
            orders = [tuple(order) for order in json.loads(held.read_text(encoding="utf-8")).get("orders", [])]
        except (json.JSONDecodeError, TypeError) as error:
            raise ValueError(f"{held}: not a held-out record ({error})") from None
    return families, orders


class ComposedTextMotionDataset(TextMotionDataset):
    """TextMotionDataset followed by `compositions` synthetic items and then `retimed` copies: items
    past the real clips are compositions drawn once from `seed` (`draw_compositions`), each with a
    caption of either clip drawn per epoch and joined with the composition's connective, the two
    clips' frames one after the other; then clips played faster or slower (training.data.tempo, by
    at most `max_tempo_change`), with a caption of the clip drawn per epoch. Crops and shortening
    apply to real clips only; a synthetic item is used whole."""

    def __init__(
        self,
        reader: HumanML3DReader,
        split: str = "train",
        *,
        compositions: int = 0,
        seed: int = 0,
        families: dict[str, tuple[str, ...]] | None = None,
        forbidden: Sequence[Sequence[str]] = (),
        retimed: int = 0,
        max_tempo_change: float = 0.25,
        **options,
    ):
        super().__init__(reader, split, seed=seed, **options)
        self.compositions = draw_compositions(self.clips, compositions, seed, self.max_length, families, forbidden)
        self.retimings = draw_retimings(self.clips, retimed, seed, self.max_length, max_tempo_change, families)
        self._retimed_cache: dict[int, np.ndarray] = {}  # a copy's features are fixed, so made once

    def __len__(self) -> int:
        return len(self.clips) + len(self.compositions) + len(self.retimings)

    def __getitem__(self, index: int) -> dict:
        if index < len(self.clips):
            return super().__getitem__(index)
        if index >= len(self.clips) + len(self.compositions):
            return self._retimed_item(index)
        composition = self.compositions[index - len(self.clips)]
        rng = self._rng(index)
        first = composition.first.captions[int(rng.integers(len(composition.first.captions)))]
        second = composition.second.captions[int(rng.integers(len(composition.second.captions)))]
        item = self._padded_item(
            composition_features(self.reader, composition),
            f"{composition.first.id}+{composition.second.id}",
            composition.first.source_id,
        )
        return {
            **item,
            "text": join_captions(first.text, second.text, composition.connective),
            "tokens": list(first.tokens) + list(second.tokens),
        }

    def _retimed_item(self, index: int) -> dict:
        slot = index - len(self.clips) - len(self.compositions)
        retiming = self.retimings[slot]
        if slot not in self._retimed_cache:
            self._retimed_cache[slot] = retimed_features(self.reader, retiming)
        caption = retiming.clip.captions[int(self._rng(index).integers(len(retiming.clip.captions)))]
        item = self._padded_item(
            self._retimed_cache[slot], f"{retiming.clip.id}@{retiming.speed:.3f}#{slot}", retiming.clip.source_id
        )
        return {**item, "text": caption.text, "tokens": list(caption.tokens)}
