"""`python -m training preview DIR/ID | FILE.npy`: a stick-figure film strip PNG of a corpus clip with
its captions, or of a joints file (e.g. generated motion) with the lines given by --text."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "clip",
        help="DIR/ID: a HumanML3D-layout directory and a clip id, e.g. corpus/000012 or "
        "corpus/M000012; or a joints file FILE.npy (T, J, 3), metres, Y up",
    )
    parser.add_argument("--out", help="PNG to write (default: DIR/previews/ID.png, or FILE.png)")
    parser.add_argument("--frames", type=int, default=8, help="poses in the strip (default 8)")
    parser.add_argument(
        "--text",
        action="append",
        default=None,
        metavar="LINE",
        help="a line to write under the strip (repeatable); default: the clip's captions",
    )
    parser.add_argument("--title", default=None, help="title above the strip (default: the clip id or file name)")


def _load_joints_file(path: Path):
    import numpy as np

    from backend.motion.skeleton import SKELETONS

    try:
        joints = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise UserError(f"{path}: cannot be read as a .npy array ({error})") from None
    if joints.ndim == 4 and joints.shape[0] >= 1:
        joints = joints[0]  # several samples: the first
    by_joints = {skeleton.num_joints: skeleton for skeleton in SKELETONS.values()}
    if joints.ndim != 3 or joints.shape[2] != 3 or joints.shape[1] not in by_joints:
        raise UserError(f"{path}: expected joints (T, J, 3) with J in {sorted(by_joints)}; got {joints.shape}")
    if not np.all(np.isfinite(joints)):
        raise UserError(f"{path}: joints contain NaN or inf")
    skeleton = by_joints[joints.shape[1]]
    return joints.astype(np.float64) / skeleton.unit_scale, skeleton


def run(args: argparse.Namespace) -> int:
    from training.corpus.preview import load_clip, render_film_strip

    if args.frames < 1:
        raise UserError(f"--frames must be at least 1, got {args.frames}")
    clip = Path(args.clip)
    if clip.suffix == ".npy":
        if not clip.is_file():
            raise UserError(f"{clip}: file not found")
        joints, skeleton = _load_joints_file(clip)
        captions, fps, title = list(args.text or []), skeleton.fps, args.title or clip.stem
        out = Path(args.out) if args.out else clip.with_suffix(".png")
    else:
        directory, clip_id = clip.parent, clip.name
        try:
            joints, captions, skeleton, fps = load_clip(directory, clip_id)
        except (FileNotFoundError, ValueError) as error:
            raise UserError(str(error)) from None
        captions = list(args.text) if args.text else captions
        title = args.title or clip_id
        out = Path(args.out) if args.out else directory / "previews" / f"{clip_id}.png"
    render_film_strip(joints, captions, out, skeleton=skeleton, fps=fps, frames=args.frames, title=title)
    print(out)
    return 0
