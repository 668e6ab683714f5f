"""The main job behind `./lamp`: one prompt to an animated armature in a .blend, a BVH, the generated
joints and a preview film strip captioned by the model itself.

    ./lamp "a person walks forward, then waves with the right hand"
    python -m lamp_blender.headless.main_job [PROMPT ...] [--seed N] [--seconds S] [--bundle DIR] [--out DIR]

Writes into the output folder (--out, else $LAMP_OUT, else <checkout>/out), named by the prompt's
slug: <slug>.blend (SMPL-style armature, its action with a fake user), <slug>.bvh, <slug>.npy (joints
(T, 22, 3) as generated), <slug>.png (film strip with the prompt and the model's caption under it)
and <slug>.json (the batch summary plus the preview). The bundle is --bundle, else $LAMP_BUNDLE,
else <checkout>/models/default. The generation runs through the batch (headless/batch.py) in this
process (the bpy module); the preview through `python -m training preview`. Not part of the extension
zip.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

from . import batch

DEFAULT_PROMPT = "a person walks forward, then waves with the right hand"
NO_CAPTION_LINE = "(this bundle has no captioning stage)"
CHECKOUT = Path(__file__).resolve().parents[2]
MAX_SLUG_CHARS = 60
PREVIEW_TIMEOUT_S = 300


class MainJobError(Exception):
    """A failure reported as one line; `code` is the exit status (2: bad input, 1: anything else)."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def slug(prompt: str) -> str:
    """ "a person walks forward, then waves" -> "a_person_walks_forward_then_waves" (ASCII letters and
    digits, at most MAX_SLUG_CHARS, cut at a word; "motion" when nothing is left)."""
    words = re.findall(r"[a-z0-9]+", prompt.lower())
    text = ""
    for word in words:
        candidate = f"{text}_{word}" if text else word
        if len(candidate) > MAX_SLUG_CHARS:
            break
        text = candidate
    return text or (words[0][:MAX_SLUG_CHARS] if words else "motion")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="./lamp",
        description="Text to motion: a .blend with an animated SMPL-style armature, a BVH and a "
        "captioned preview, from the default model bundle.",
    )
    parser.add_argument("prompt", nargs="*", help=f'the motion to make (default: "{DEFAULT_PROMPT}")')
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    parser.add_argument("--seconds", type=float, help="length in seconds (default: the bundle's estimate)")
    parser.add_argument("--bundle", type=Path, help="model bundle (default: $LAMP_BUNDLE, else models/default)")
    parser.add_argument("--out", type=Path, help="output folder (default: $LAMP_OUT, else out/ in the checkout)")
    return parser


def output_paths(folder: Path, name: str) -> dict[str, Path]:
    return {
        kind: folder / f"{name}{suffix}"
        for kind, suffix in (
            ("blend", ".blend"),
            ("bvh", ".bvh"),
            ("joints", ".npy"),
            ("preview", ".png"),
            ("summary", ".json"),
        )
    }


def resolve_bundle(given: Path | None) -> Path:
    bundle = given or Path(os.environ.get("LAMP_BUNDLE") or CHECKOUT / "models" / "default")
    if not (bundle / "manifest.json").is_file():
        where = "--bundle" if given else ("$LAMP_BUNDLE" if os.environ.get("LAMP_BUNDLE") else "the default bundle")
        raise MainJobError(
            f"{where} {bundle}: no model bundle there (manifest.json missing); make one with "
            "`python -m training pipeline --data DIR --out models/default` or point LAMP_BUNDLE "
            "at one",
            code=2,
        )
    return bundle


def generate(prompt: str, args, bundle: Path, paths: dict[str, Path]) -> dict:
    """The batch run (blend, BVH, joints, caption, summary) -> its summary."""
    argv = [
        "--prompt",
        prompt,
        "--seed",
        str(args.seed),
        "--bundle",
        str(bundle),
        "--out",
        str(paths["blend"]),
        "--bvh",
        str(paths["bvh"]),
        "--joints",
        str(paths["joints"]),
        "--caption",
        "--summary",
        str(paths["summary"]),
    ]
    if args.seconds is not None:
        argv += ["--seconds", str(args.seconds)]
    code = batch.main(argv)
    if code:
        raise MainJobError("", code=code)  # the batch has printed its one-line error
    try:
        return json.loads(paths["summary"].read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise MainJobError(f"{paths['summary']}: the batch summary cannot be read ({error})") from None


def preview_lines(prompt: str, caption: str | None) -> list[str]:
    return [f"prompt: {prompt}", f"caption: {caption if caption else NO_CAPTION_LINE}"]


def render_preview(joints: Path, out: Path, lines: list[str]) -> None:
    command = [sys.executable, "-m", "training", "preview", str(joints), "--out", str(out)]
    for line in lines:
        command += ["--text", line]
    try:
        completed = subprocess.run(command, capture_output=True, text=True, timeout=PREVIEW_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise MainJobError(f"the preview of {joints} took over {PREVIEW_TIMEOUT_S} s") from None
    if completed.returncode != 0 or not out.is_file():
        reason = (completed.stderr.strip().splitlines() or ["no message"])[-1]
        raise MainJobError(f"the preview of {joints} failed: {reason}")


def write_json(path: Path, content: dict) -> None:
    temp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        temp.write_text(json.dumps(content, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
        os.replace(temp, path)
    finally:
        if temp.exists():
            temp.unlink()


def run(args) -> int:
    prompt = " ".join(args.prompt).strip() or DEFAULT_PROMPT
    bundle = resolve_bundle(args.bundle)
    folder = args.out or Path(os.environ.get("LAMP_OUT") or CHECKOUT / "out")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise MainJobError(f"output folder {folder}: {error.strerror or error}", code=2) from None
    paths = output_paths(folder.absolute(), slug(prompt))
    summary = generate(prompt, args, bundle, paths)
    lines = preview_lines(prompt, summary.get("caption"))
    render_preview(paths["joints"], paths["preview"], lines)
    summary["files"]["preview"] = str(paths["preview"])
    summary["files"]["summary"] = str(paths["summary"])
    write_json(paths["summary"], summary)
    print(f"\n'{prompt}': {summary['frames']} frames at {summary['fps']:g} fps, seed {summary['seed']}")
    print(lines[1])
    width = max(len(kind) for kind in paths)
    for kind, path in paths.items():
        print(f"  {kind:<{width}}  {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except MainJobError as error:
        if str(error):
            print(f"error: {error}", file=sys.stderr, flush=True)
        return error.code


if __name__ == "__main__":
    sys.exit(main())
