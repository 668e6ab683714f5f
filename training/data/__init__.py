"""Data sets in the HumanML3D layout: the on-disk reader and the torch Datasets built on it.

Reading (training.data.humanml3d, training.data.texts):

    reader = HumanML3DReader(root, skeleton=None, *, mean_path=None, std_path=None, cache=False,
                             crop_overrun_frames=1)
        root: folder with new_joint_vecs/, new_joints/, texts/, Mean.npy, Std.npy, <split>.txt.
        skeleton: "t2m" | "kit" | Skeleton | None (detected from the feature dim: 263 t2m, 251 kit).
    reader.skeleton, reader.feature_dim, reader.fps
    reader.available_splits() -> list[str]          # e.g. ["all", "test", "train", "val"]
    reader.split_ids(split) -> list[str]
    reader.clips(split, *, captions=True, min_frames=None, max_frames=199) -> ClipSet
        MoMask's filtering: files outside [min_frames (skeleton's), max_frames] are skipped; each timed
        caption becomes its own sub-clip (id "<source>:<line>"); skips are counted (ClipSet.skipped,
        reader.skipped, reader.report()) and logged once per call.
    reader.features(clip) -> ndarray (clip.length, D) float32, raw (checked: shape, finite)
    reader.joints(clip) -> ndarray (clip.length, J, 3) float32
    reader.captions(source_id) -> list[Caption]
    reader.mean_std() -> (mean (D,), std (D,)) checked: shape (D,), finite, std > 0
    reader.normalizer(feature_bias=1.0) -> backend.motion.normalize.Normalizer from those
    Clip(id, source_id, start, end, captions); .length, .is_subclip
    Caption(text, tokens, start, end, line, nan_time); .whole_clip, .words, .pos_tags, .frame_range(fps)
    parse_caption_line(line, path, line_number) -> Caption; read_captions(path) -> list[Caption]
    DataError(ValueError): .file, .line, .reason -- every malformed input; str() is "file:line: reason".

Datasets (training.data.datasets); items are dicts: motion FloatTensor (L, D) normalised and zero-
padded, mask BoolTensor (L,), length int (multiple of 4), id, source_id; text datasets add text, tokens.
Randomness is a function of (seed, epoch, index): set_epoch(e) for new draws, identical across workers.

    MotionWindowDataset(reader, split="train", *, window=64, seed=0, normalizer=None,
                        min_frames=None, max_frames=None)                      # VQ-VAE windows, L = window
    TextMotionDataset(reader, split="train", *, seed=0, normalizer=None, max_length=196,
                      shorten_probability=1/3, min_frames=None, max_frames=199, clips=None)   # L = 196
    EvalTextMotionDataset(reader, split="test", *, seed=0, ...same...)  # lengths in [min_frames, 196]
        .with_seed(seed) -> the same clips with another seed (one per evaluation repeat)
    collate_motion(items, pad_to=None) -> {motion (B, L, D), mask (B, L), lengths (B,), ids, source_ids}
    collate_text_motion(items, pad_to=None) -> the same + texts: list[str], tokens: list[list[str]]
        L is the longest item rounded up to 4, or pad_to.

normalizer: any object with normalize(ndarray) -> ndarray; None uses reader.normalizer(), i.e. the
folder's Mean/Std (or the reader's mean_path/std_path) as they are. A stage that trains with T2M's
root/foot-contact weighting passes normalizer=reader.normalizer(feature_bias=5.0).
"""

from training.data.datasets import (
    UNIT_LENGTH,
    EvalTextMotionDataset,
    MotionWindowDataset,
    TextMotionDataset,
    choose_length,
    collate_motion,
    collate_text_motion,
)
from training.data.errors import DataError
from training.data.humanml3d import MOMASK_MAX_FRAMES, SKIP_REASONS, Clip, ClipSet, HumanML3DReader
from training.data.texts import Caption, parse_caption_line, read_captions

__all__ = [
    "Caption",
    "Clip",
    "ClipSet",
    "DataError",
    "EvalTextMotionDataset",
    "HumanML3DReader",
    "MOMASK_MAX_FRAMES",
    "MotionWindowDataset",
    "SKIP_REASONS",
    "TextMotionDataset",
    "UNIT_LENGTH",
    "choose_length",
    "collate_motion",
    "collate_text_motion",
    "parse_caption_line",
    "read_captions",
]
