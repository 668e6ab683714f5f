"""The inference engine: one loaded bundle, its stages built lazily, safe for concurrent callers.

    engine = Engine("models/default")           # reads and verifies the manifest only
    engine.embed_text(["a person walks"])        # (B, D) normalised float32
    engine.embed_motion([joints_or_features])    # (B, Q, D) normalised per-query float32
    engine.embed_motion([...], pooled=True)      # (B, D) normalised mean of those (what libraries store)
    engine.generate(["a person walks"], seconds=3, seed=0, samples=2)   # [Generation] per text
    engine.calibration                           # the bundle's calibrated thresholds (backend.calibration)
    engine.generate(["a person walks"], seconds=3, foot_lock=False)     # fitted, feet not locked
    engine.estimate_frames(["a person jumps twice"])  # [52]: the length estimator's frames per text
    engine.inpaint("a person sits down", joints, keep=[(0, 40)], frames=120)  # Generation
    engine.caption([joints_or_features], beams=1)   # [str] per motion (needs an m2t stage)
    engine.info()

Generation: each text gets `samples` samples with seeds seed, seed + 1, ...; a sample's result is
the same alone or batched with others (its own generator; see backend.generation). With batching on
(the default), generate calls arriving within a few milliseconds of each other with the same
guidance and iterations are merged into one forward pass by a small queue (`GenerateBatcher`).

Every sample carries `match`, LaMP's cosine of its pooled motion embedding with its prompt's
embedding (one small LaMP pass per call); with `rank` the samples come best first by it. Below the
bundle's calibrated `calibration.match_threshold` the model may not know the motion.

Every generated or in-painted clip is finished by `backend.generation.finish_motion` before anyone
sees it: fitted onto the bundle skeleton's bone lengths, its planted feet locked (`foot_lock=False`
turns that off); a sample's features are those of its final joints (computed on first use: ranking
embeds them). In-painting returns the kept frames exactly as given (with `align`, the input's own
frames) and neither fits nor locks them.

Motions are accepted as global joint positions (T, J, 3) (what Blender sends) or as HumanML3D
features (T, F); joints become features at this boundary. Clips longer than the LaMP stage's crop
(196 frames) are cut to their first crop, as the library and Stage 2's evaluation see them (and
the captioner's training, whose crop is the same).

Captioning loads the m2t stage (the base LLM and its adapter) on first use, not in `warm_up`: it
is the largest model (SmolLM2-135M: about 0.5 GB as float32) and the one a session may never need.
"""

from __future__ import annotations

import os
import queue
import threading
from concurrent.futures import Future
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from backend.bundle import (
    Bundle,
    BundleError,
    load_bundle,
    load_lamp_model,
    load_length_estimator,
    load_t2m_model,
    load_vq_model,
)
from backend.generation import Generation, MotionSample
from backend.motion.features import features_from_joints
from backend.text_checks import check_text

if TYPE_CHECKING:
    from collections.abc import Callable

    from backend.generation import GeneratedMotion

CONDITION_CACHE_ENTRIES = 1024  # prepared text conditions kept (they are small: C x H floats)
MAX_BATCH_SAMPLES = 64  # samples merged into one forward pass at most
# Motions decoded together under the model lock: a generation waits for one such chunk, not for a
# whole request (16 motions at 8 beams take ~40 s on 2 cores). 4 costs ~14% of 16's throughput.
MAX_CAPTION_BATCH = 4


class StageMissingError(BundleError):
    """The bundle has no such stage (e.g. captions from a bundle without m2t)."""


class StageBrokenError(StageMissingError):
    """The bundle lists the stage, but its files are damaged or missing: only what needs it fails."""


def pick_device(requested: str = "auto") -> str:
    import torch

    if requested != "auto":
        return requested
    if torch.cuda.is_available():
        return "cuda"
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return "mps"
    return "cpu"


@dataclass
class _Job:
    """One generate call's samples, waiting in the batching queue."""

    texts: list[str]
    frames: list[int]
    seeds: list[int]
    guidance: float
    iterations: int
    future: Future


class GenerateBatcher:
    """Merges generate jobs that arrive within `window_s` of the first and share guidance and
    iterations into one forward pass (at most `max_samples` samples); each sample keeps its seed."""

    def __init__(
        self,
        run: Callable[[list[str], list[int], list[int], float, int], GeneratedMotion],
        window_s: float = 0.005,
        max_samples: int = MAX_BATCH_SAMPLES,
    ):
        self._run = run  # run(texts, frames, seeds, guidance, iterations) -> GeneratedMotion
        self.window_s, self.max_samples = window_s, max_samples
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._closing = threading.Lock()  # orders submit against close, so no job lands behind the close
        self._closed = False
        self._pending: list[_Job] = []  # collected, not yet run (only the loop's thread touches it while it runs)
        self._thread = threading.Thread(target=self._loop, name="generate-batcher", daemon=True)
        self._thread.start()
        self.batches = 0  # forward passes run (for tests and benchmarks)

    def submit(
        self, texts: Sequence[str], frames: Sequence[int], seeds: Sequence[int], guidance: float, iterations: int
    ) -> Future:
        job = _Job(list(texts), list(frames), list(seeds), guidance, iterations, Future())
        with self._closing:
            if self._closed:  # the loop is gone or going: nobody would ever answer
                job.future.set_exception(RuntimeError("the generation queue is closed"))
                return job.future
            self._queue.put(job)
        return job.future

    def close(self) -> None:
        with self._closing:
            self._closed = True
            self._queue.put(None)
        self._thread.join(timeout=10)

    def _collect(self, first: _Job) -> tuple[list[_Job], list[_Job], bool]:
        """(the jobs merged with `first`, jobs left for later, whether close was asked)."""
        import time

        merged, later, size = [first], [], len(first.texts)
        deadline = time.monotonic() + self.window_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return merged, later, False
            try:
                job = self._queue.get(timeout=remaining)
            except queue.Empty:
                return merged, later, False
            if job is None:
                return merged, later, True
            if (job.guidance, job.iterations) == (first.guidance, first.iterations) and size + len(
                job.texts
            ) <= self.max_samples:
                merged.append(job)
                size += len(job.texts)
            else:
                later.append(job)

    def _loop(self) -> None:
        try:
            self._serve()
        finally:  # closed, or the thread died: later submits fail at once, queued ones are answered
            with self._closing:
                self._closed = True
            left, self._pending = list(self._pending), []
            while True:
                try:
                    left.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            for job in left:
                if job is not None and not job.future.done():
                    job.future.set_exception(RuntimeError("the generation queue is closed"))

    def _serve(self) -> None:
        closing = False
        while True:
            if self._pending:
                first = self._pending.pop(0)
            elif closing:
                return
            else:
                first = self._queue.get()
                if first is None:
                    return
            merged, later, closed = self._collect(first)
            closing = closing or closed
            # Jobs that did not fit wait for the next pass, the compatible ones merged first.
            self._pending.extend(later)
            compatible = [j for j in self._pending if (j.guidance, j.iterations) == (first.guidance, first.iterations)]
            for job in compatible:
                if sum(len(j.texts) for j in merged) + len(job.texts) > self.max_samples:
                    break
                merged.append(job)
                self._pending.remove(job)
            self._execute(merged)

    def _execute(self, jobs: list[_Job]) -> None:
        texts = [t for j in jobs for t in j.texts]
        frames = [f for j in jobs for f in j.frames]
        seeds = [s for j in jobs for s in j.seeds]
        try:
            generated = self._run(texts, frames, seeds, jobs[0].guidance, jobs[0].iterations)
            self.batches += 1
        except Exception as error:
            if len(jobs) == 1:
                jobs[0].future.set_exception(error)
            else:  # one caller's bad input must not fail the others merged with it: each alone
                for i, job in enumerate(jobs):
                    try:
                        self._execute([job])
                    except BaseException as fatal:  # the thread is going down: answer the rest first
                        for rest in jobs[i + 1 :]:
                            rest.future.set_exception(fatal)
                        raise
            return
        except BaseException as error:  # the thread is going down: nobody is left waiting in vain
            for job in jobs:
                job.future.set_exception(error)
            raise
        start = 0
        for job in jobs:
            part = slice(start, start + len(job.texts))
            start = part.stop
            job.future.set_result(
                type(generated)(generated.motion[part], generated.frames[part], generated.codes[part])
            )


class Engine:
    def __init__(
        self,
        bundle: str | os.PathLike | Bundle,
        device: str = "auto",
        batching: bool = True,
        batch_window_ms: float = 5.0,
        llm_cache_dir: str | os.PathLike | None = None,
        precision: str = "fp32",
    ):
        from backend.generation import check_precision

        self.precision = check_precision(precision)  # of text-to-motion decoding (generation.transformer_precision)
        # a damaged optional stage disables only what needs it (require_stage says which and why)
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle, allow_broken_stages=True)
        self.device = pick_device(device)
        self._lock = threading.RLock()  # guards lazy loading and the forward passes
        self._lamp = None
        self._encoder = None
        self._generation = None
        self._captioner = None
        self._llm_cache_dir = llm_cache_dir  # where a GGUF base LLM is converted (backend.models.llm)
        self._normalizer = self.bundle.normalizer()
        self.batching = batching
        self._batch_window_s = batch_window_ms / 1000.0
        self._batcher: GenerateBatcher | None = None
        from backend.calibration import read_calibration

        # read once: a service keeps the thresholds it started with (a recalibration needs a restart)
        self.calibration = read_calibration(self.bundle)

    # -- stages ---------------------------------------------------------------------------------
    def require_stage(self, name: str) -> None:
        reason = getattr(self.bundle, "broken", {}).get(name)
        if reason is not None:
            raise StageBrokenError(
                f"the bundle {self.bundle.path} lists a {name} stage that cannot be used ({reason}); "
                "the other stages still serve"
            )
        if not self.bundle.has_stage(name):
            raise StageMissingError(
                f"the bundle {self.bundle.path} has no {name} stage "
                f"(it holds: {', '.join(sorted(self.bundle.stages))}); write one with `python -m training bundle --{name} RUN`"
            )

    @property
    def loaded_stages(self) -> list[str]:
        return (
            (["vq", "lamp"] if self._lamp is not None else [])
            + (["t2m"] if self._generation is not None else [])
            + (["m2t"] if self._captioner is not None else [])
        )

    def _retrieval(self):
        """(LaMP model, frozen motion encoder), built on first use."""
        with self._lock:
            if self._lamp is None:
                from backend.models.lamp import FrozenMotionEncoder

                vq = load_vq_model(self.bundle, self.device)
                lamp = load_lamp_model(self.bundle, self.device)
                self._encoder = FrozenMotionEncoder(vq).to(self.device)
                self._lamp = lamp
            return self._lamp, self._encoder

    def _generation_models(self):
        """GenerationModels (t2m, lamp, vq, length estimator), built on first use."""
        self.require_stage("t2m")
        with self._lock:
            if self._generation is None:
                from backend.generation import ConditionCache, GenerationModels

                lamp, encoder = self._retrieval()
                t2m = load_t2m_model(self.bundle, self.device)
                conditions = ConditionCache(lamp, t2m.config, max_entries=CONDITION_CACHE_ENTRIES)
                self._generation = GenerationModels(
                    t2m=t2m,
                    lamp=lamp,
                    vqvae=encoder.vqvae,
                    conditions=conditions,
                    length_estimator=load_length_estimator(self.bundle, self.device),
                    precision=self.precision,
                )
            return self._generation

    def _captioning(self):
        """The m2t stage's Captioner on the engine's LaMP model, built on first use."""
        self.require_stage("m2t")
        with self._lock:
            if self._captioner is None:
                from backend.bundle import load_m2t_model

                lamp, _ = self._retrieval()
                self._captioner = load_m2t_model(self.bundle, lamp, self.device, self._llm_cache_dir)
            return self._captioner

    def warm_up(self) -> None:
        self._retrieval()
        if self.bundle.has_stage("t2m"):
            self._generation_models()

    def close(self) -> None:
        """Stop the batching thread (the engine still answers, unbatched)."""
        with self._lock:
            batcher, self._batcher = self._batcher, None
            self.batching = False
        if batcher is not None:
            batcher.close()

    @property
    def max_frames(self) -> int:
        return int(self.bundle.stages["lamp"].extra.get("max_frames", 196))

    # -- embeddings -----------------------------------------------------------------------------
    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        """Captions -> (B, D) float32 normalised text embeddings."""
        import torch

        texts = self._check_texts(texts)
        model, _ = self._retrieval()
        with self._lock, torch.no_grad():
            return model.encode_text(list(texts)).float().cpu().numpy()

    def to_features(self, motion: np.ndarray) -> np.ndarray:
        """(T, J, 3) joints or (T, F) features -> (T', F) float64 features."""
        motion = np.asarray(motion, dtype=np.float64)
        joints, dims = self.bundle.num_joints, self.bundle.feature_dim
        if not np.all(np.isfinite(motion)):
            raise ValueError("motion contains NaN or inf")
        if motion.ndim == 3 and motion.shape[1:] == (joints, 3):
            if motion.shape[0] < 2:
                raise ValueError("joints need at least 2 frames")
            return features_from_joints(motion, self.bundle.skeleton)
        if motion.ndim == 2 and motion.shape[1] == dims:
            return motion
        raise ValueError(f"motion must be joints (T, {joints}, 3) or features (T, {dims}); got {motion.shape}")

    def _motion_batch(self, motions: Sequence[np.ndarray] | np.ndarray, max_frames: int):
        """Joints or features per clip -> (B, T, F) normalised float32 features (zero-padded) and
        (B,) frame lengths, each clip cut to its first `max_frames` frames."""
        if isinstance(motions, np.ndarray) and motions.ndim in (2, 3) and motions.dtype != object:
            motions = [motions]
        clips = [self.to_features(m)[:max_frames] for m in motions]
        if not clips:
            raise ValueError("no motions given")
        _, encoder = self._retrieval()
        for clip in clips:
            if len(clip) < encoder.downsample:
                raise ValueError(f"a motion needs at least {encoder.downsample} feature frames; got {len(clip)}")
        longest = max(len(c) for c in clips)
        batch = np.zeros((len(clips), longest, self.bundle.feature_dim), dtype=np.float32)
        for i, clip in enumerate(clips):
            batch[i, : len(clip)] = self._normalizer.normalize(clip)
        return batch, np.array([len(c) for c in clips], dtype=np.int64)

    def embed_motion(self, motions: Sequence[np.ndarray], pooled: bool = False) -> np.ndarray:
        """Joints (T, J, 3) or features (T, F) per clip -> (B, Q, D) float32 per-query embeddings, or
        with `pooled` the model's (B, D) pooled embedding (normalised mean of the queries)."""
        import torch

        batch, lengths = self._motion_batch(motions, self.max_frames)
        model, encoder = self._retrieval()
        with self._lock, torch.no_grad():
            tokens = encoder(torch.from_numpy(batch).to(self.device), torch.from_numpy(lengths))
            embedding = model.encode_motion(tokens.features, tokens.lengths)
            return (embedding.pooled if pooled else embedding.queries).float().cpu().numpy()

    # -- captions -------------------------------------------------------------------------------
    def caption_defaults(self) -> dict:
        """{beams, max_new_tokens} of the bundle's m2t stage (beams 1 = greedy)."""
        self.require_stage("m2t")
        config = self.bundle.stages["m2t"].config  # an M2TConfig dict, as the writer stores it
        return {"beams": int(config["beams"]), "max_new_tokens": int(config["max_new_tokens"])}

    def caption(
        self, motions: Sequence[np.ndarray] | np.ndarray, beams: int | None = None, max_new_tokens: int | None = None
    ) -> list[str]:
        """One caption per motion (joints (T, J, 3) or features (T, F), as `embed_motion` takes
        them): LaMP query outputs -> the m2t captioner, beam search with `beams` (1 = greedy) up to
        `max_new_tokens`, both defaulting to the bundle's; with beams, LaMP picks among the beams and
        the bundle's `rerank_samples` sampled captions. StageMissingError without an m2t stage.
        A caption is the same alone or batched with others (up to float rounding)."""
        import torch

        defaults = self.caption_defaults()
        beams = defaults["beams"] if beams is None else int(beams)
        max_new_tokens = defaults["max_new_tokens"] if max_new_tokens is None else int(max_new_tokens)
        if beams < 1:
            raise ValueError(f"beams must be >= 1; got {beams}")
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1; got {max_new_tokens}")
        crop = min(self.max_frames, int(self.bundle.stages["m2t"].extra.get("max_frames", self.max_frames)))
        batch, lengths = self._motion_batch(motions, crop)
        captioner = self._captioning()
        _, encoder = self._retrieval()
        captions: list[str] = []
        for start in range(0, len(batch), MAX_CAPTION_BATCH):
            part = slice(start, start + MAX_CAPTION_BATCH)
            # the lock is taken per chunk: other callers' embeddings and generations interleave
            with self._lock, torch.no_grad():
                tokens = encoder(torch.from_numpy(batch[part]).to(self.device), torch.from_numpy(lengths[part]))
                captions += captioner.caption(
                    features=tokens.features, lengths=tokens.lengths, beams=beams, max_new_tokens=max_new_tokens
                )
        return captions

    # -- generation -----------------------------------------------------------------------------
    def generation_defaults(self) -> dict:
        """{guidance, iterations, max_frames} of the bundle's t2m stage."""
        self.require_stage("t2m")
        return self.bundle.generation_defaults()

    def estimate_frames(self, texts: str | Sequence[str]) -> list[int] | None:
        """The length estimator's most probable length per text, in frames (multiples of 4, at most
        the model's 196): what `generate` makes when given no length. None when the bundle's t2m
        stage has no length estimator."""
        from backend.generation import token_lengths

        texts = self._check_texts(texts)
        models = self._generation_models()
        if models.length_estimator is None:
            return None
        with self._lock:
            return [int(n) for n in (token_lengths(models, texts, None) * models.downsample).tolist()]

    def _settings(self, guidance: float | None, iterations: int | None) -> tuple[float, int]:
        import math

        defaults = self.generation_defaults()
        guidance = defaults["guidance"] if guidance is None else float(guidance)
        iterations = defaults["iterations"] if iterations is None else int(iterations)
        if not math.isfinite(guidance) or guidance < 0:
            raise ValueError(f"guidance must be a finite number >= 0; got {guidance}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1; got {iterations}")
        return guidance, iterations

    @staticmethod
    def _check_texts(texts: str | Sequence[str]) -> list[str]:
        if isinstance(texts, str):
            texts = [texts]
        texts = list(texts)
        if not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise ValueError("text must be a non-empty string (or a non-empty list of them)")
        for i, text in enumerate(texts):
            check_text(text, "text" if len(texts) == 1 else f"text {i}")
        return texts

    def _run_generation(
        self,
        texts: Sequence[str],
        frames: Sequence[int],
        seeds: Sequence[int],
        guidance: float,
        iterations: int,
        **options,
    ):
        from backend.generation import generate_features

        models = self._generation_models()
        with self._lock:
            return generate_features(models, texts, frames, seeds, guidance=guidance, iterations=iterations, **options)

    def _submit(
        self, texts: Sequence[str], frames: Sequence[int], seeds: Sequence[int], guidance: float, iterations: int
    ):
        """Generated motion of these samples, through the batching queue when it is on."""
        with self._lock:
            if self.batching and self._batcher is None:
                self._batcher = GenerateBatcher(self._run_generation, self._batch_window_s)
            batcher = self._batcher if self.batching else None
        if batcher is None:
            return self._run_generation(texts, frames, seeds, guidance, iterations)
        return batcher.submit(texts, frames, seeds, guidance, iterations).result()

    def _finish(self, features: np.ndarray, joints: np.ndarray, foot_lock: bool, keep_frames: np.ndarray | None = None):
        """A decoded clip -> what users get (`backend.generation.finish_motion`)."""
        from backend.generation import decoded_contacts, finish_motion

        return finish_motion(
            joints,
            decoded_contacts(features, self.bundle.skeleton),
            keep_frames=keep_frames,
            foot_lock=foot_lock,
            skeleton=self.bundle.skeleton,
            fps=self.bundle.fps,
        )

    def generate(
        self,
        texts: str | Sequence[str],
        seconds: float | None = None,
        frames: int | None = None,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        samples: int = 1,
        rank: bool = False,
        foot_lock: bool = True,
    ) -> list[Generation]:
        """Per text `samples` motions (seeds seed, seed + 1, ...), each joints (T, J, 3) and features
        (T, F) float32. Length from `seconds` or `frames` (multiples of 4, at most 196), else
        predicted per text. guidance (eq. 4's a) and iterations default to the bundle's. Every sample
        gets LaMP's match to the text (`MotionSample.match`); with `rank` each text's samples come best
        first by it.
        Each clip is fitted onto the bundle's skeleton and, with `foot_lock`, its planted feet
        locked (see the module docstring)."""
        from backend.generation import frames_from_request, to_clips

        texts = self._check_texts(texts)
        if int(samples) < 1:
            raise ValueError(f"samples must be >= 1; got {samples}")
        samples, seed = int(samples), int(seed)
        guidance, iterations = self._settings(guidance, iterations)
        models = self._generation_models()
        length = frames_from_request(seconds, frames, self.bundle.fps, models.downsample, models.max_frames)
        if length is None:
            per_text = self.estimate_frames(texts)
            if per_text is None:
                raise ValueError("no length given and the model has no length estimator; give seconds or frames")
        else:
            per_text = [length] * len(texts)
        all_texts = [t for t in texts for _ in range(samples)]
        all_frames = [f for f in per_text for _ in range(samples)]
        seeds = [seed + i for _ in texts for i in range(samples)]
        generated = self._submit(all_texts, all_frames, seeds, guidance, iterations)
        foot_lock = bool(foot_lock)
        clips = [
            self._finish(features, joints, foot_lock)
            for features, joints in to_clips(generated, self._normalizer, self.bundle.skeleton)
        ]
        codes = _code_rows(generated)
        out = []
        for j, text in enumerate(texts):
            rows = range(j * samples, (j + 1) * samples)
            out.append(
                Generation(
                    text=text,
                    frames=int(per_text[j]),
                    guidance=guidance,
                    iterations=iterations,
                    samples=[
                        MotionSample(
                            seeds[r],
                            clips[r].joints,
                            codes[r],
                            fit=clips[r].fit,
                            lock=clips[r].lock,
                            skeleton=self.bundle.skeleton,
                        )
                        for r in rows
                    ],
                    foot_lock=foot_lock,
                )
            )
        return [self._scored(generation, rank) for generation in out]

    def _scored(self, generation: Generation, rank: bool) -> Generation:
        """Each sample with its match (the cosine of LaMP's pooled motion embedding to the text's),
        with `rank` ordered best first (ties keep seed order). On held-out prompts of the embedded
        corpus, LaMP's pick of 8 samples passes the caption checkers more often than the first sample
        (docs/experiments.md, Stage 3)."""
        text = self.embed_text([generation.text])[0]
        motion = self.embed_motion([sample.features for sample in generation.samples], pooled=True)
        scores = motion @ text  # both normalised, as a library's scores
        order = np.argsort(-scores, kind="stable") if rank else np.arange(len(scores))
        return replace(generation, samples=[replace(generation.samples[i], match=float(scores[i])) for i in order])

    def inpaint(
        self,
        text: str,
        joints: np.ndarray,
        keep: Sequence[Sequence[int]],
        seconds: float | None = None,
        frames: int | None = None,
        seed: int = 0,
        guidance: float | None = None,
        iterations: int | None = None,
        samples: int = 1,
        align: bool = True,
        rank: bool = False,
        foot_lock: bool = True,
    ) -> Generation:
        """Temporal in-painting from joints (T_in, J, 3): the tokens of the `keep` frame ranges
        [start, end) come from the input, the rest is generated for `text`. The output has `frames`
        (or `seconds`) frames, default the input's length rounded down to a multiple of 4; "continue"
        is keep=[(0, T_in)] with a longer output, "in-between" keep=[(0, a), (b, T)]. With `align`
        the output is rotated about +Y and moved so that its kept frames sit on the input's, and the
        kept frames are the input's own, exactly (float32); without it they are the model's
        reconstruction where it put them. Kept frames are never fitted nor locked; the generated
        ones are fitted and, with `foot_lock`, locked, as in `generate`. Every sample gets its match
        and `rank` orders the samples, as in `generate`."""
        import torch

        from backend.generation import (
            align_to_reference,
            frames_from_request,
            inpaint_features,
            prepare_inpainting_input,
            to_clips,
        )

        text = self._check_texts(text)[0]
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 3 or joints.shape[1:] != (self.bundle.num_joints, 3) or len(joints) < 2:
            raise ValueError(f"joints must have shape (T >= 2, {self.bundle.num_joints}, 3); got {joints.shape}")
        if not np.all(np.isfinite(joints)):
            raise ValueError("joints contain NaN or inf")
        if int(samples) < 1:
            raise ValueError(f"samples must be >= 1; got {samples}")
        samples, seed = int(samples), int(seed)
        guidance, iterations = self._settings(guidance, iterations)
        models = self._generation_models()
        length = frames_from_request(seconds, frames, self.bundle.fps, models.downsample, models.max_frames)
        if length is None:
            length = min(models.max_frames, (len(joints) - 1) // models.downsample * models.downsample)
            if length < models.downsample:
                raise ValueError(f"joints: too short to in-paint ({len(joints)} frames); give frames or seconds")
        prepared = prepare_inpainting_input(
            joints, length, keep, self._normalizer, self.bundle.skeleton, models.downsample
        )
        motion = torch.from_numpy(prepared.motion)[None].repeat(samples, 1, 1)
        seeds = [seed + i for i in range(samples)]
        with self._lock:
            generated = inpaint_features(
                models,
                [text] * samples,
                motion,
                [prepared.ranges] * samples,
                seeds,
                guidance=guidance,
                iterations=iterations,
            )
        clips = to_clips(generated, self._normalizer, self.bundle.skeleton)
        kept = np.zeros(length, bool)  # (the ranges lie within the input and the output)
        for start, end in prepared.ranges:
            kept[start:end] = True
        kept_index = np.flatnonzero(kept)
        foot_lock = bool(foot_lock)
        results = []
        for s, (features, moved), codes in zip(seeds, clips, _code_rows(generated)):
            if align:
                moved = align_to_reference(moved, prepared.reference, prepared.ranges)
                moved[kept_index] = prepared.reference[kept_index]  # the user's own frames, exactly
            finished = self._finish(features, moved, foot_lock, keep_frames=kept)
            results.append(
                MotionSample(
                    s, finished.joints, codes, fit=finished.fit, lock=finished.lock, skeleton=self.bundle.skeleton
                )
            )
        generation = Generation(
            text=text, frames=length, guidance=guidance, iterations=iterations, samples=results, foot_lock=foot_lock
        )
        return self._scored(generation, rank)

    def info(self) -> dict:
        info = {
            **self.bundle.info(),
            "device": self.device,
            "loaded": self.loaded_stages,
            "batching": self.batching,
            "precision": self.precision,
            "calibration": self.calibration.summary(),
        }
        if self.bundle.has_stage("t2m"):
            info["generation"] = self.bundle.generation_defaults()
        if self.bundle.has_stage("m2t"):
            info["captioning"] = self.caption_defaults()
        return info


def _code_rows(generated: GeneratedMotion) -> list[np.ndarray]:
    codes = generated.codes.cpu().numpy()
    return [row[row >= 0].astype(np.int64) for row in codes]


def similarity(text: np.ndarray, motion_queries: np.ndarray) -> np.ndarray:
    """text (Bt, D), motion (Bm, Q, D), all normalised -> (Bt, Bm) cosine of the best query
    (Stage 2's evaluation similarity, `max_over_queries_similarity`)."""
    return np.einsum("td,mqd->tmq", text, motion_queries).max(axis=-1)


def default_bundle_path() -> Path:
    """models/default/ beside the package (the repository's default bundle)."""
    return Path(__file__).resolve().parents[2] / "models" / "default"
