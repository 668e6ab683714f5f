"""Stick-figure film strips of clips, so a person can look at what a corpus holds.

A strip is a row of poses sampled evenly over the clip, seen from the front-right in an
orthographic three-quarter view (the character starts facing screen right): bones drawn along the
skeleton's kinematic chains, left limbs blue and right limbs red, the ground line, and the root's
trail on the floor (the whole path, faint, with the part walked so far darker). The clip's
captions are written under the strip. matplotlib with the Agg backend, so no display is needed.
"""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

import numpy as np

from backend.files import atomic_write
from backend.motion.skeleton import SKELETONS, Skeleton, get_skeleton

LEFT_COLOUR = "#1f5fbf"
RIGHT_COLOUR = "#c8302c"
CENTRE_COLOUR = "#333333"
VIEW_AZIMUTH_DEGREES = -60.0  # camera direction about +Y from the character's initial facing
VIEW_ELEVATION_DEGREES = 12.0


def load_clip(directory: str | os.PathLike, clip_id: str) -> tuple[np.ndarray, list[str], Skeleton, float]:
    """(joints (T, J, 3) in metres, captions, skeleton, fps) of clip `clip_id` in a HumanML3D-layout
    directory. The skeleton comes from corpus.json when there is one, else from the joint count."""
    directory = Path(directory)
    joints_path = directory / "new_joints" / f"{clip_id}.npy"
    if not joints_path.is_file():
        raise FileNotFoundError(f"{joints_path}: no such clip (expected DIR/ID with DIR/new_joints/ID.npy)")
    joints = np.load(joints_path).astype(np.float64)
    manifest = directory / "corpus.json"
    if manifest.is_file():
        skeleton = get_skeleton(json.loads(manifest.read_text())["skeleton"])
    else:
        by_joints = {s.num_joints: s for s in SKELETONS.values()}
        if joints.ndim != 3 or joints.shape[1] not in by_joints:
            raise ValueError(f"{joints_path}: expected (T, 22 or 21, 3) joints, got {joints.shape}")
        skeleton = by_joints[joints.shape[1]]
    if joints.ndim != 3 or joints.shape[1:] != (skeleton.num_joints, 3):
        raise ValueError(f"{joints_path}: expected (T, {skeleton.num_joints}, 3) joints, got {joints.shape}")
    captions = []
    text_path = directory / "texts" / f"{clip_id}.txt"
    if text_path.is_file():
        for line in text_path.read_text().splitlines():
            if line.strip():
                captions.append(line.split("#", 1)[0].strip())
    return joints / skeleton.unit_scale, captions, skeleton, skeleton.fps


def _view_axes(azimuth_degrees: float, elevation_degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Screen right and screen up (unit 3-vectors) of an orthographic camera."""
    az, el = np.radians(azimuth_degrees), np.radians(elevation_degrees)
    towards_camera = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
    looking = -towards_camera
    right = np.cross(looking, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, looking)
    return right, up


def _chain_colour(chain: tuple[int, ...], skeleton: Skeleton) -> str:
    lefts = {left for left, _ in skeleton.mirror_pairs}
    rights = {right for _, right in skeleton.mirror_pairs}
    members = set(chain)
    if members & lefts and not members & rights:
        return LEFT_COLOUR
    if members & rights and not members & lefts:
        return RIGHT_COLOUR
    return CENTRE_COLOUR


def render_film_strip(
    joints: np.ndarray,
    captions: list[str],
    out: str | os.PathLike,
    skeleton: str | Skeleton = "t2m",
    fps: float | None = None,
    frames: int = 8,
    title: str | None = None,
) -> Path:
    """Write a PNG film strip of joints (T, J, 3) (metres, Y up) with captions; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    skel = get_skeleton(skeleton)
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (skel.num_joints, 3):
        raise ValueError(f"joints: expected (T, {skel.num_joints}, 3), got {joints.shape}")
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    fps = float(fps or skel.fps)
    T = joints.shape[0]
    picks = np.unique(np.linspace(0, T - 1, min(frames, T)).round().astype(int))

    right, up = _view_axes(VIEW_AZIMUTH_DEGREES, VIEW_ELEVATION_DEGREES)
    floor = joints[..., 1].min()
    screen = np.stack([joints @ right, joints @ up], axis=-1)  # (T, J, 2)
    ground = joints[:, 0].copy()
    ground[:, 1] = floor
    trail = np.stack([ground @ right, ground @ up], axis=-1)  # (T, 2)
    floor_y = trail[:, 1]
    height = float(screen[..., 1].max() - floor_y.min())
    half_width = 0.55 * max(height, 1e-3)

    wrapped = [textwrap.fill(f"• {c}", 120) for c in captions] or ["(no captions)"]
    caption_lines = sum(w.count("\n") + 1 for w in wrapped)
    panel = 1.7
    fig = plt.figure(figsize=(panel * len(picks), panel * 1.45 + 0.22 * caption_lines + 0.5), dpi=110)
    strip_height = panel * 1.45 / fig.get_figheight()
    top = 1.0 - 0.35 / fig.get_figheight()
    for k, t in enumerate(picks):
        ax = fig.add_axes([k / len(picks), top - strip_height, 1.0 / len(picks), strip_height])
        centre = screen[t, 0, 0]
        ax.set_xlim(centre - half_width, centre + half_width)
        ax.set_ylim(floor_y.min() - 0.12 * height, floor_y.min() + 1.15 * height)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.plot([centre - half_width, centre + half_width], [floor_y[t]] * 2, color="#999999", lw=1.0)
        ax.plot(trail[:, 0], trail[:, 1], color="#d9d9d9", lw=1.0, ls="--")
        ax.plot(trail[: t + 1, 0], trail[: t + 1, 1], color="#7a7a7a", lw=1.3)
        for chain in skel.kinematic_chains:
            pts = screen[t, list(chain)]
            ax.plot(pts[:, 0], pts[:, 1], color=_chain_colour(chain, skel), lw=2.2, solid_capstyle="round")
        ax.scatter(screen[t, :, 0], screen[t, :, 1], s=4, color="black", zorder=3)
        ax.text(centre, floor_y.min() - 0.1 * height, f"{t / fps:.1f} s", ha="center", va="bottom", fontsize=7)
    header = title or "clip"
    fig.text(
        0.005,
        1.0 - 0.05 / fig.get_figheight(),
        f"{header}  ·  {T} frames, {T / fps:.1f} s at {fps:g} fps  ·  left limbs blue, right red",
        fontsize=8,
        va="top",
    )
    fig.text(
        0.01,
        top - strip_height - 0.05 / fig.get_figheight(),
        "\n".join(wrapped),
        fontsize=8,
        va="top",
        family="sans-serif",
    )

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        atomic_write(out, lambda f: fig.savefig(f, format="png"))
    finally:
        plt.close(fig)
    return out
