"""Text -> motion on plain models: LaMP text condition -> T2M code tokens -> VQ decoder -> features
-> joints. Training (evaluation) and the engine (serving) both generate through this module.

    models = GenerationModels(t2m, lamp, vqvae, length_estimator, precision="fp32")  # or "bf16"
    generate_features(models, texts, frames=None, seeds=None, guidance=..., iterations=...) -> GeneratedMotion
    inpaint_features(models, texts, motion, keep_frames, seeds=None, ...) -> GeneratedMotion
    to_clips(generated, normalizer, skeleton) -> [(features (T, F), joints (T, J, 3))] float32 per sample
    finish_motion(joints, contacts, keep_frames=None, foot_lock=True) -> FinishedMotion (what users get)
    frames_from_request(seconds, frames, fps, downsample, max_frames) -> int | None
    prepare_inpainting_input(joints, frames, keep_ranges, normalizer, skeleton, downsample) -> InpaintingInput
    align_to_reference(joints, reference, frames) -> joints moved onto the reference
    MotionSample, Generation: the finished samples of one text, as the engine returns them

What users get (the engine, so the service, the CLI, Blender and the batch) is `finish_motion` of
each decoded clip: fitted onto the skeleton's bone lengths (`backend.motion.skeleton_fit`: the
decoded joints' bones vary from frame to frame, a rig's cannot), then, unless turned off, its planted
feet locked (`backend.motion.foot_lock`, on `planted_contacts` of the decoded contact channels); its
features are those of the final joints (`features_of`). In-painting's kept frames are neither
fitted nor locked.

Every sample has its own seeded torch.Generator, and the transformer draws a fixed shape of noise
per sample, so a sample's result does not depend on what else is in its batch (up to float
rounding of batched matrix products). Lengths are token counts x the VQ's downsampling (4): given
in frames (multiples of 4 up to 196) or seconds (rounded to the nearest multiple of 4), or
predicted from the text by the length estimator.
"""

from __future__ import annotations

import contextlib
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np
import torch

from backend.models.lamp import masked_mean
from backend.models.numerals import extract_counts
from backend.models.t2m import count_rows, inpainting_mask, make_generators, prepare_condition
from backend.motion.features import feature_layout, features_from_joints, joints_from_features

if TYPE_CHECKING:
    from backend.models.lamp import LampModel
    from backend.models.t2m import T2MConfig
    from backend.motion.normalize import Normalizer


class TextConditionEncoder:
    """Captions -> raw T2M conditions (B, Q or 1, H) from the source `config.condition_source` names:
    the frozen LaMP model's query outputs after they cross-attend to the caption ("lamp_queries"),
    its text transformer's pooled output ("lamp_text", pooled as LaMP pools its text feature), or
    the pretrained BERT that LaMP started from, mean-pooled ("bert"; loaded from LaMP's BERT folder
    on first use). The last two are the Table 6 ablation's conditions. With `config.count_tokens`
    the captions' counts are taken out of the words first (backend.models.numerals) and follow as
    `count_rows`."""

    def __init__(self, lamp: LampModel, config: T2MConfig):
        self.lamp = lamp
        self.source = config.condition_source
        self.text_tokens = config.text_tokens
        self.count_tokens = config.count_tokens
        if self.text_tokens > lamp.config.max_text_tokens:
            raise ValueError(
                f"T2MConfig.text_tokens {self.text_tokens} exceeds the LaMP model's "
                f"max_text_tokens {lamp.config.max_text_tokens}"
            )
        self._bert = None

    @torch.no_grad()
    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        if not self.count_tokens:
            return self._encode(texts)
        counted = [extract_counts(text) for text in texts]
        encoded = self._encode([item.text for item in counted])
        counts = count_rows([item.counts for item in counted], self.count_tokens, encoded.shape[2])
        return torch.cat([encoded, counts.to(encoded.device, encoded.dtype)], dim=1)

    def _encode(self, texts: Sequence[str]) -> torch.Tensor:
        if self.source == "lamp_queries" and self.text_tokens:
            return self._queries_and_words(texts)
        if self.source == "lamp_queries":
            return self.lamp.text_condition(texts)
        if self.source == "lamp_text":
            input_ids, text_mask = self.lamp.tokenize(texts)
            _, hidden = self.lamp.text_features(input_ids, text_mask)
            if self.lamp.config.text_pooling == "cls":
                return hidden[:, :1]
            return masked_mean(hidden, text_mask)[:, None]
        return self._bert_condition(texts)

    def _queries_and_words(self, texts: Sequence[str]) -> torch.Tensor:
        """(B, Q + text_tokens, H): the query outputs, then the caption's token states, zero rows
        past the caption (see `T2MConfig.text_tokens`)."""
        queries, hidden, text_mask = self.lamp.text_condition_with_states(texts)
        words = hidden.new_zeros(hidden.shape[0], self.text_tokens, hidden.shape[2])
        count = min(self.text_tokens, hidden.shape[1])
        words[:, :count] = hidden[:, :count] * text_mask[:, :count, None].to(hidden.dtype)
        return torch.cat([queries, words], dim=1)

    def _bert_condition(self, texts: Sequence[str]) -> torch.Tensor:
        if self._bert is None:
            from backend.models.lamp import load_bert

            bert, tokenizer = load_bert(self.lamp.config.bert_path)
            device = next(self.lamp.parameters()).device
            self._bert = (bert.to(device).eval(), tokenizer)
        bert, tokenizer = self._bert
        device = next(bert.parameters()).device
        batch = tokenizer(
            list(texts), padding=True, truncation=True, max_length=self.lamp.config.max_text_tokens, return_tensors="pt"
        )
        text_mask = batch["attention_mask"].to(device).bool()
        hidden = bert(input_ids=batch["input_ids"].to(device), attention_mask=text_mask.long()).last_hidden_state
        return masked_mean(hidden, text_mask)[:, None]


class ConditionCache:
    """Captions -> prepared T2M conditions (B, C, H) (see `TextConditionEncoder`), each caption
    computed once (the text encoders are frozen and in eval mode, so a caption's condition never
    changes). `max_entries` bounds the cache (least recently used first out) for a long-running
    service; None: unbounded."""

    def __init__(self, lamp: LampModel, config: T2MConfig, batch_size: int = 64, max_entries: int | None = None):
        self.lamp = lamp
        self.config = config
        self.encoder = TextConditionEncoder(lamp, config)
        self.batch_size = batch_size
        self.max_entries = max_entries
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()

    def __len__(self) -> int:
        return len(self._cache)

    @torch.no_grad()
    def __call__(self, texts: Sequence[str], device: torch.device | str = "cpu") -> torch.Tensor:
        found = {text: self._cache[text] for text in dict.fromkeys(texts) if text in self._cache}
        missing = [text for text in dict.fromkeys(texts) if text not in found]
        for start in range(0, len(missing), self.batch_size):
            chunk = missing[start : start + self.batch_size]
            prepared = prepare_condition(self.encoder(chunk).float(), self.config).cpu()
            found.update(zip(chunk, prepared))
        for text, value in found.items():
            self._cache[text] = value
            self._cache.move_to_end(text)
        while self.max_entries is not None and len(self._cache) > self.max_entries:
            self._cache.popitem(last=False)
        return torch.stack([found[text] for text in texts]).to(device)


PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str, name: str = "precision") -> str:
    """`precision` if it is one of PRECISIONS, else a ValueError naming `name`."""
    if precision not in PRECISIONS:
        raise ValueError(f"{name} must be one of {PRECISIONS}; got {precision!r}")
    return precision


def transformer_precision(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The context the T2M transformer decodes in: nothing for "fp32"; bf16 autocast for "bf16"
    (its matrix products and so its logits in bf16; the logits are cast to fp32 before eq. 4's mix
    and the sampling). bf16 pays where the hardware multiplies it natively and batches are large:
    on this project's AMX CPU the paper's sizes ran 1.75x faster at batch 32 and no faster at
    batch 1 (GPUs not measured); on CPUs that emulate bf16 it is slower. Codes differ from fp32's,
    so a bundle's measured results are fp32's; a sample still depends only on its own seed."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@dataclass
class GenerationModels:
    """The models text -> motion needs, all frozen and in eval mode."""

    t2m: torch.nn.Module  # MaskedTokenTransformer
    lamp: torch.nn.Module  # LampModel (text condition, text embeddings for the length estimator)
    vqvae: torch.nn.Module  # VQVAE (decode; encode for in-painting)
    length_estimator: torch.nn.Module | None = None
    conditions: ConditionCache | None = field(default=None, repr=False)
    precision: str = "fp32"  # of the T2M transformer's decoding: "fp32" or "bf16" (see `transformer_precision`)

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.conditions is None:
            self.conditions = ConditionCache(self.lamp, self.t2m.config)

    @property
    def downsample(self) -> int:
        return int(self.vqvae.config.downsample)

    @property
    def max_frames(self) -> int:
        return int(self.t2m.config.max_tokens) * self.downsample

    @property
    def device(self) -> torch.device:
        return next(self.t2m.parameters()).device


class GeneratedMotion(NamedTuple):
    motion: torch.Tensor  # (B, T, D) normalised features (the VQ's normalisation), zero after each length
    frames: torch.Tensor  # (B,) frames per sample
    codes: torch.Tensor  # (B, N) code indices, -1 after each length


# -- lengths -----------------------------------------------------------------------------------------
def frames_from_request(
    seconds: float | None = None,
    frames: int | None = None,
    fps: float = 20.0,
    downsample: int = 4,
    max_frames: int = 196,
) -> int | None:
    """The clip length in frames from `seconds` (rounded to the nearest multiple of `downsample`) or
    `frames` (which must be a multiple of it); None when neither is given (the length estimator
    decides). Raises ValueError naming the field."""
    if seconds is not None and frames is not None:
        raise ValueError("give seconds or frames, not both")
    if seconds is not None:
        seconds = float(seconds)
        if not math.isfinite(seconds) or seconds <= 0:
            raise ValueError(f"seconds must be a positive number; got {seconds}")
        if seconds * fps > max_frames + downsample / 2:
            raise ValueError(f"seconds: at most {max_frames / fps:g} s ({max_frames} frames); got {seconds:g}")
        # Half up (not Python's half-to-even), so 2.1 s at 20 fps is 44 frames, not 40.
        return int(min(max_frames, max(downsample, downsample * math.floor(seconds * fps / downsample + 0.5))))
    if frames is not None:
        frames = int(frames)
        if not downsample <= frames <= max_frames or frames % downsample:
            raise ValueError(f"frames must be a multiple of {downsample} in {downsample}..{max_frames}; got {frames}")
        return frames
    return None


def token_lengths(models: GenerationModels, texts: Sequence[str], frames: Sequence[int] | None) -> torch.Tensor:
    """(B,) token counts: frames // downsample, or the length estimator's most probable count."""
    downsample, max_frames = models.downsample, models.max_frames
    if frames is None:
        if models.length_estimator is None:
            raise ValueError("no length given and the model has no length estimator; give seconds or frames")
        estimator = models.length_estimator
        return estimator.predict_tokens(estimator.inputs(models.lamp.encode_text, texts))
    frames = [int(f) for f in frames]
    bad = [f for f in frames if f % downsample or not downsample <= f <= max_frames]
    if bad or len(frames) != len(texts):
        raise ValueError(
            f"frames must be one per text, multiples of {downsample} in {downsample}..{max_frames}; got {frames}"
        )
    return torch.tensor(frames) // downsample


# -- generation --------------------------------------------------------------------------------------
@torch.no_grad()
def generate_features(
    models: GenerationModels,
    texts: Sequence[str],
    frames: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    *,
    guidance: float | None = None,
    iterations: int | None = None,
    attention: str | None = None,
    keep: torch.Tensor | None = None,
    keep_codes: torch.Tensor | None = None,
) -> GeneratedMotion:
    """Captions -> normalised motion features. `frames` per sample (multiples of 4 up to max_frames);
    None asks the length estimator. `seeds` per sample (default 0, 1, ...). Defaults of guidance,
    iterations and attention come from the T2M config; the transformer decodes in `models.precision`."""
    texts = list(texts)
    if not texts:
        raise ValueError("no texts given")
    seeds = list(range(len(texts))) if seeds is None else list(seeds)
    if len(seeds) != len(texts):
        raise ValueError(f"{len(texts)} texts but {len(seeds)} seeds")
    device = models.device
    tokens = token_lengths(models, texts, frames).to(device)
    condition = models.conditions(texts, device)
    with transformer_precision(models.precision, device):
        codes = models.t2m.generate(
            condition,
            tokens,
            make_generators(seeds),
            guidance=guidance,
            iterations=iterations,
            attention=attention,
            keep=keep,
            keep_codes=keep_codes,
        )
    motion = models.vqvae.decode(codes.clamp(min=0), tokens)
    return GeneratedMotion(motion=motion, frames=tokens * models.downsample, codes=codes)


@torch.no_grad()
def inpaint_features(
    models: GenerationModels,
    texts: Sequence[str],
    motion: torch.Tensor,
    keep_frames: Sequence[Sequence[tuple[int, int]]],
    seeds: Sequence[int] | None = None,
    **options,
) -> GeneratedMotion:
    """Temporal in-painting: motion (B, T, D) normalised features (T a multiple of 4, the output
    length), keep_frames per sample a list of [start, end) frame ranges whose tokens are kept from the
    motion's VQ codes; the rest is generated for the captions. Prefix given ("continue"): [(0, f)];
    suffix given: [(f, T)]; both ends given ("in-between"): [(0, a), (b, T)]."""
    downsample = models.downsample
    batch, frames = motion.shape[:2]
    if len(keep_frames) != batch or len(texts) != batch:
        raise ValueError(f"need one caption and one list of kept frame ranges per motion ({batch})")
    device = models.device
    codes, _ = models.vqvae.encode(motion.to(device))
    keep = torch.stack([inpainting_mask(ranges, frames // downsample, downsample) for ranges in keep_frames]).to(device)
    return generate_features(models, texts, [frames] * batch, seeds, keep=keep, keep_codes=codes, **options)


def to_clips(
    generated: GeneratedMotion, normalizer: Normalizer, skeleton: str = "t2m"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per sample (features (T, F), joints (T, J, 3)), both float32: each cut to its length,
    denormalised, and recovered to global joint positions (Y-up, root starting at the origin)."""
    motion = generated.motion.float().cpu().numpy()
    clips = []
    for row, frames in zip(motion, generated.frames.tolist()):
        features = normalizer.denormalize(row[:frames].astype(np.float64))
        joints = joints_from_features(features, skeleton)
        clips.append((features.astype(np.float32), joints.astype(np.float32)))
    return clips


# -- what users get ------------------------------------------------------------------------------------
class FinishedMotion(NamedTuple):
    joints: np.ndarray  # (T, J, 3) float32: fitted onto the skeleton, planted feet locked (unless off)
    fit: dict | None  # FitResult.summary(): how far the fit moved hands and feet (None: not fitted)
    lock: dict | None  # the lock's summary (None when off): planted frames, max_drift, max_pelvis_drop, ...


def features_of(joints: np.ndarray, skeleton: str = "t2m") -> np.ndarray:
    """(T, F) float64 HumanML3D features of joints (T, J, 3), one row per frame like a decoded clip's:
    HumanML3D's features of T frames describe T + 1 joint frames, so the joints are continued by one
    frame at their last velocity (the last row repeats the last step's velocities and contacts)."""
    joints = np.asarray(joints, dtype=np.float64)
    after = joints[-1:] + (joints[-1:] - joints[-2:-1]) if len(joints) > 1 else joints[-1:]
    return features_from_joints(np.concatenate([joints, after], axis=0), skeleton)


def decoded_contacts(features: np.ndarray, skeleton: str = "t2m") -> np.ndarray:
    """(T, 4) the foot-contact channels of decoded features (T, F)."""
    return np.asarray(features)[:, feature_layout(skeleton).foot_contacts]


def finish_motion(
    joints: np.ndarray,
    contacts: np.ndarray,
    *,
    keep_frames: np.ndarray | None = None,
    foot_lock: bool = True,
    skeleton: str = "t2m",
    fps: float = 20.0,
) -> FinishedMotion:
    """A decoded clip -> what users get: joints (T, J, 3) fitted onto the skeleton's target bone
    lengths (`fit_to_skeleton`), then with `foot_lock` its planted feet pinned (`foot_lock` on
    `planted_contacts` of `contacts`, the clip's decoded channels (T, 4) or (T-1, 4)). keep_frames
    (T,) bool: frames returned exactly as given (in-painting's kept frames), neither fitted nor
    locked. The lock keeps its guarantees (bone lengths, no knee flip, nothing sunk below the floor,
    the pelvis lowered by at most its max_drop: beyond, a foot falls short and the summary's
    max_drift says by how much). The decoded features no longer describe these joints: whoever
    needs features computes them from the joints (`features_of`; the engine's samples do on first use).

    The fit and the lock know the t2m skeleton only: other skeletons' clips come back as decoded
    (fit and lock None)."""
    from backend.motion import foot_lock as locking
    from backend.motion.skeleton import T2M
    from backend.motion.skeleton_fit import fit_to_skeleton

    joints = np.asarray(joints, dtype=np.float64)
    keep = None if keep_frames is None else np.asarray(keep_frames, dtype=bool)
    fit_summary = lock_summary = None
    if skeleton == "t2m":
        lengths = np.asarray(T2M.bone_lengths, dtype=np.float64)
        fit = fit_to_skeleton(joints, lengths, keep_frames=keep)
        joints, fit_summary = fit.joints, fit.summary()
        if foot_lock:
            planted = locking.planted_contacts(joints, contacts, fps)
            # the skeleton's lengths, not the clip's median: kept frames (a user's) may have other bones
            lock = locking.foot_lock(joints, planted, bone_lengths=lengths, keep_frames=keep)
            joints = lock.joints
            lock_summary = {
                "planted_frames": list(lock.locked_frames),
                "max_drift": lock.max_drift,
                "max_pelvis_drop": lock.max_pelvis_drop,
                "reverted_frames": lock.reverted_frames,
            }
    return FinishedMotion(joints=joints.astype(np.float32), fit=fit_summary, lock=lock_summary)


# -- in-painting from joints ---------------------------------------------------------------------------
class InpaintingInput(NamedTuple):
    motion: np.ndarray  # (T, F) normalised features, T the output length
    ranges: list[tuple[int, int]]  # kept [start, end) frame ranges
    reference: np.ndarray  # (T_in, J, 3) the input joints (for placing the output back where they were)


def prepare_inpainting_input(
    joints: np.ndarray,
    frames: int,
    keep_ranges: Sequence[Sequence[int]],
    normalizer: Normalizer,
    skeleton: str = "t2m",
    downsample: int = 4,
) -> InpaintingInput:
    """Input joints (T_in, J, 3) -> the normalised feature clip of the output length `frames` with
    the kept ranges (in frames of the input, which must lie within its T_in - 1 feature frames and
    cover at least one whole token). Frames past the input are filled with its mean (zero after
    normalisation); they are generated, never kept."""
    joints = np.asarray(joints, dtype=np.float64)
    if not np.all(np.isfinite(joints)):
        raise ValueError("joints contain NaN or inf")
    with np.errstate(all="ignore"):
        features = features_from_joints(joints, skeleton)
    if not np.all(np.isfinite(features)):  # e.g. positions so large that their products overflow
        raise ValueError("joints: their features are not finite (positions too large?)")
    available = min(len(features), frames)
    ranges = []
    for i, pair in enumerate(keep_ranges):
        if len(pair) != 2:
            raise ValueError(f"keep[{i}] must be [start, end]; got {list(pair)}")
        start, end = int(pair[0]), int(pair[1])
        if not 0 <= start < end:
            raise ValueError(f"keep[{i}] must satisfy 0 <= start < end; got [{start}, {end}]")
        if end > available:
            raise ValueError(
                f"keep[{i}] ends at frame {end}, past the {available} frames of the input that the "
                f"output of {frames} frames can keep (an input of T frames has T - 1 to keep: "
                f"[0, T - 1] keeps all of it)"
            )
        ranges.append((start, end))
    if not ranges:
        raise ValueError("keep must give at least one frame range")
    tokens = frames // downsample
    if not bool(inpainting_mask(ranges, tokens, downsample).any()):
        raise ValueError(
            f"keep: the ranges cover no whole {downsample}-frame token; keep at least {downsample} "
            f"aligned frames (e.g. [0, {downsample}])"
        )
    motion = np.zeros((frames, features.shape[1]), dtype=np.float32)
    motion[:available] = normalizer.normalize(features[:available])
    return InpaintingInput(motion=motion, ranges=ranges, reference=joints.astype(np.float32))


def align_to_reference(joints: np.ndarray, reference: np.ndarray, ranges: Sequence[tuple[int, int]]) -> np.ndarray:
    """Move generated joints (T, J, 3) by the rotation about +Y and the translation that best fit
    (least squares) their kept frames onto the same frames of the reference (T_ref, J, 3); features
    start every clip at the origin facing +Z, so without this a continuation would jump."""
    frames = sorted({t for start, end in ranges for t in range(start, min(end, len(joints), len(reference)))})
    if not frames:
        return joints
    moved, target = (
        joints[frames].reshape(-1, 3).astype(np.float64),
        reference[frames].reshape(-1, 3).astype(np.float64),
    )
    # XZ as complex numbers: the best rotation is the phase of sum(target * conj(moved)) after centring.
    source_xz, target_xz = moved[:, 0] + 1j * moved[:, 2], target[:, 0] + 1j * target[:, 2]
    source_mean, target_mean = source_xz.mean(), target_xz.mean()
    cross = np.sum((target_xz - target_mean) * np.conj(source_xz - source_mean))
    rotation = cross / abs(cross) if abs(cross) > 1e-12 else 1.0
    all_xz = (joints[..., 0] + 1j * joints[..., 2]).astype(np.complex128)
    placed_xz = rotation * (all_xz - source_mean) + target_mean
    out = np.empty_like(joints, dtype=np.float64)
    out[..., 0], out[..., 2] = placed_xz.real, placed_xz.imag
    out[..., 1] = joints[..., 1] + (target[:, 1].mean() - moved[:, 1].mean())
    return out.astype(joints.dtype)


# -- what the engine returns -------------------------------------------------------------------
@dataclass(frozen=True)
class MotionSample:
    seed: int
    joints: np.ndarray  # (T, J, 3) float32 global positions, Y-up, metres (fitted, feet locked unless off)
    codes: np.ndarray  # (T / 4,) int64 the VQ code tokens it was decoded from
    match: float | None = None  # LaMP's pooled text-motion cosine to the prompt (the engine always sets it)
    fit: dict | None = None  # how far the skeleton fit moved hands and feet (FitResult.summary(), metres)
    lock: dict | None = None  # the foot lock's summary (finish_motion); None when the lock was off
    skeleton: str = "t2m"

    @cached_property
    def features(self) -> np.ndarray:
        """(T, F) float32 HumanML3D features (denormalised) of `joints`, computed on first use (ranking
        embeds them; the service and the CLI never read them). Not the decoded features: those
        describe the joints before the fit and the lock."""
        return features_of(self.joints, self.skeleton).astype(np.float32)


@dataclass(frozen=True)
class Generation:
    """The samples of one text."""

    text: str
    frames: int
    guidance: float
    iterations: int
    samples: list[MotionSample]
    foot_lock: bool = True  # whether planted feet were locked

    def joints(self) -> np.ndarray:
        """(M, T, J, 3) float32."""
        return np.stack([s.joints for s in self.samples])
