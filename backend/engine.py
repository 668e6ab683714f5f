"""The inference engine: one loaded bundle, its stages built lazily, safe for concurrent callers.

    engine = Engine("models/default")           # reads and verifies the manifest only
    engine.embed_text(["a person walks"])        # (B, D) normalised float32
    engine.embed_motion([joints_or_features])    # (B, Q, D) normalised per-query float32
    engine.info()

Motions are accepted as global joint positions (T, J, 3) (what Blender sends) or as HumanML3D
features (T, F); joints become features at this boundary. Clips longer than the LaMP stage's crop
(196 frames) are cut to their first crop, as the library and Stage 2's evaluation see them.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Sequence

import numpy as np

from backend.bundle import Bundle, BundleError, load_bundle, load_lamp_model, load_vq_model
from backend.motion.features import features_from_joints


class StageMissingError(BundleError):
    """The bundle has no such stage (e.g. captions from a bundle without m2t)."""


def pick_device(requested: str = "auto") -> str:
    import torch

    if requested != "auto":
        return requested
    if torch.cuda.is_available():
        return "cuda"
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return "mps"
    return "cpu"


class Engine:
    def __init__(self, bundle: str | os.PathLike | Bundle, device: str = "auto"):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.device = pick_device(device)
        self._lock = threading.RLock()  # guards lazy loading and the forward passes
        self._lamp = None
        self._encoder = None
        self._normalizer = self.bundle.normalizer()

    # -- stages ---------------------------------------------------------------------------------
    def require_stage(self, name: str) -> None:
        if not self.bundle.has_stage(name):
            raise StageMissingError(
                f"the bundle {self.bundle.path} has no {name} stage "
                f"(it holds: {', '.join(sorted(self.bundle.stages))}); write one with `python -m backend bundle --{name} RUN`"
            )

    @property
    def loaded_stages(self) -> list[str]:
        return ["vq", "lamp"] if self._lamp is not None else []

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

    def warm_up(self) -> None:
        self._retrieval()

    @property
    def max_frames(self) -> int:
        return int(self.bundle.stages["lamp"].extra.get("max_frames", 196))

    # -- embeddings -----------------------------------------------------------------------------
    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        """Captions -> (B, D) float32 normalised text embeddings."""
        import torch

        if isinstance(texts, str):
            texts = [texts]
        if not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise ValueError("texts must be a non-empty list of non-empty strings")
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

    def embed_motion(self, motions: Sequence[np.ndarray]) -> np.ndarray:
        """Joints (T, J, 3) or features (T, F) per clip -> (B, Q, D) float32 per-query embeddings."""
        import torch

        if isinstance(motions, np.ndarray) and motions.ndim in (2, 3) and motions.dtype != object:
            motions = [motions]
        clips = [self.to_features(m)[: self.max_frames] for m in motions]
        if not clips:
            raise ValueError("no motions given")
        model, encoder = self._retrieval()
        downsample = encoder.downsample
        for clip in clips:
            if len(clip) < downsample:
                raise ValueError(f"a motion needs at least {downsample} feature frames; got {len(clip)}")
        longest = max(len(c) for c in clips)
        batch = np.zeros((len(clips), longest, self.bundle.feature_dim), dtype=np.float32)
        for i, clip in enumerate(clips):
            batch[i, : len(clip)] = self._normalizer.normalize(clip)
        lengths = torch.tensor([len(c) for c in clips])
        with self._lock, torch.no_grad():
            tokens = encoder(torch.from_numpy(batch).to(self.device), lengths)
            embedding = model.encode_motion(tokens.features, tokens.lengths)
            return embedding.queries.float().cpu().numpy()

    def info(self) -> dict:
        return {**self.bundle.info(), "device": self.device, "loaded": self.loaded_stages}


def similarity(text: np.ndarray, motion_queries: np.ndarray) -> np.ndarray:
    """text (Bt, D), motion (Bm, Q, D), all normalised -> (Bt, Bm) cosine of the best query
    (Stage 2's evaluation similarity, `max_over_queries_similarity`)."""
    return np.einsum("td,mqd->tmq", text, motion_queries).max(axis=-1)


def default_bundle_path() -> Path:
    """models/default/ beside the package (the repository's default bundle)."""
    return Path(__file__).resolve().parents[1] / "models" / "default"
