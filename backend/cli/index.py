"""`python -m backend index`: a motion library from a HumanML3D-layout folder or a folder of BVH
files (captioned by the bundle)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from backend.cli.common import open_engine


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data_dir", metavar="DATA_DIR")
    parser.add_argument("--library", required=True, help="library folder")
    parser.add_argument("--split", help="index only this split (train, val, test)")
    parser.add_argument("--replace", action="store_true", help="rebuild an existing library")
    parser.add_argument("--bundle")


def run(args: argparse.Namespace) -> int:
    from backend.library import LibraryError, build_from_bvh_folder, build_from_humanml3d

    engine = open_engine(args.bundle)
    if (Path(args.data_dir) / "new_joint_vecs").is_dir():
        library = build_from_humanml3d(args.data_dir, args.library, engine, split=args.split, replace=args.replace)
    else:
        if args.split:
            raise LibraryError("--split is for HumanML3D-layout folders; a folder of BVH files has no splits")

        def progress(done: int, total: int, stage: str) -> None:
            if stage == "captioning":
                print(f"captioned {done} of {total}", file=sys.stderr, flush=True)

        library = build_from_bvh_folder(args.data_dir, args.library, engine, replace=args.replace, progress=progress)
    print(f"indexed {len(library)} motions into {library.path}")
    return 0
