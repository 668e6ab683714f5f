"""The backend's command line: bundle, info, index, search, serve (generate and caption need the
t2m / m2t stages and say so when the bundle lacks them).

Errors in the user's input (a missing bundle, a damaged library, bad arguments) print one line
and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


class UserError(Exception):
    """Printed as one line, exit code 2."""


def _engine(bundle: str | None):
    from backend.bundle import BundleError
    from backend.engine import Engine, default_bundle_path

    path = Path(bundle) if bundle else default_bundle_path()
    try:
        return Engine(path)
    except BundleError as error:
        raise UserError(f"{error}{'' if bundle else ' (pass --bundle DIR)'}") from None


def cmd_bundle(args) -> int:
    from backend.bundle import write_bundle

    bundle = write_bundle(args.out, vq_run=args.vq, lamp_run=args.lamp, t2m_run=args.t2m, m2t_run=args.m2t)
    print(json.dumps(bundle.info(), indent=2))
    return 0


def cmd_info(args) -> int:
    print(json.dumps(_engine(args.bundle).info(), indent=2))
    return 0


def cmd_index(args) -> int:
    from backend.library import build_from_humanml3d

    library = build_from_humanml3d(args.data_dir, args.library, _engine(args.bundle), split=args.split,
                                   replace=args.replace)
    print(f"indexed {len(library)} motions into {library.path}")
    return 0


def cmd_search(args) -> int:
    from backend.library import open_library

    if not args.text.strip():
        raise UserError("TEXT is empty")
    engine = _engine(args.bundle)
    hits = open_library(args.library, engine).search_text(engine, args.text, k=args.k)
    for rank, hit in enumerate(hits, 1):
        print(f"{rank:3d}  {hit.score:+.4f}  {hit.id}  {hit.caption}")
    return 0


def cmd_serve(args) -> int:
    from backend.server import HostNotAllowed, serve

    try:
        return serve(host=args.host, port=args.port, bundle=args.bundle, libraries=args.library_root)
    except HostNotAllowed as error:
        raise UserError(str(error)) from None


def _stage_command(stage: str):
    def run(args) -> int:
        _engine(args.bundle).require_stage(stage)
        raise UserError(f"the {stage} stage is present but this backend version cannot run it yet")
    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m backend", description="LaMP backend: bundles, motion search, the local service.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("bundle", help="write a model bundle from stage runs")
    p.add_argument("--vq", required=True, help="Stage 1 (VQ-VAE) run directory")
    p.add_argument("--lamp", required=True, help="Stage 2 (LaMP) run directory")
    p.add_argument("--t2m", help="Stage 3 (text-to-motion) run directory")
    p.add_argument("--m2t", help="Stage 4 (captioner) run directory")
    p.add_argument("--out", required=True, help="the new bundle folder")
    p.set_defaults(func=cmd_bundle)

    p = sub.add_parser("info", help="say what a bundle holds")
    p.add_argument("--bundle", help="bundle folder (default models/default)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("index", help="build a motion library from a HumanML3D-layout folder")
    p.add_argument("data_dir", metavar="DATA_DIR")
    p.add_argument("--library", required=True, help="library folder")
    p.add_argument("--split", help="index only this split (train, val, test)")
    p.add_argument("--replace", action="store_true", help="rebuild an existing library")
    p.add_argument("--bundle")
    p.set_defaults(func=cmd_index)

    p = sub.add_parser("search", help="search a motion library by text")
    p.add_argument("text", metavar="TEXT")
    p.add_argument("--library", required=True)
    p.add_argument("-k", type=int, default=5, help="number of hits (default 5)")
    p.add_argument("--bundle")
    p.set_defaults(func=cmd_search)

    p = sub.add_parser("serve", help="run the local HTTP service (loopback only)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0, help="0 picks a free port")
    p.add_argument("--bundle")
    p.add_argument("--library-root", help="folder whose sub-folders are the libraries served by name")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("generate", help="text to motion (needs a t2m stage)")
    p.add_argument("text", metavar="TEXT")
    p.add_argument("--out", required=True)
    p.add_argument("--bundle")
    p.set_defaults(func=_stage_command("t2m"))

    p = sub.add_parser("caption", help="caption a motion (needs an m2t stage)")
    p.add_argument("file", metavar="FILE.npy")
    p.add_argument("--bundle")
    p.set_defaults(func=_stage_command("m2t"))
    return parser


def main(argv: list[str] | None = None) -> int:
    from backend.bundle import BundleError
    from backend.library import LibraryError
    from backend.models.lamp import BertFolderError

    args = build_parser().parse_args(argv)
    if getattr(args, "k", 1) < 1:
        print("error: -k must be >= 1", file=sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, BundleError, LibraryError, BertFolderError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
