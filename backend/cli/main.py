"""Command dispatch for `python -m backend`, as `python -m training` does it: each command lives in
its own module exposing `add_arguments(parser)` and `run(args) -> int`, and only the chosen
command's module is imported.

The commands are info, index, search, serve, generate (needs a t2m stage) and caption (needs an
m2t stage; says so when the bundle lacks it). Bundles are written from training runs by
`python -m training bundle` (the backend reads bundles, never runs). Errors in the user's input
(a missing bundle, a damaged library, bad arguments) print one line and exit with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command name -> (module, one-line help, longer description or None)
COMMANDS: dict[str, tuple[str, str, str | None]] = {
    "info": ("backend.cli.info", "say what a bundle holds", None),
    "index": (
        "backend.cli.index",
        "build a motion library from a HumanML3D-layout folder or a folder of BVH files (captioned by the bundle)",
        None,
    ),
    "search": ("backend.cli.search", "search a motion library by text", None),
    "serve": ("backend.cli.serve", "run the local HTTP service (loopback only)", None),
    "generate": (
        "backend.cli.generate",
        "text to motion (needs a t2m stage)",
        "Write joints float32 (T, 22, 3) for one sample, (M, T, 22, 3) for --samples M; with --sequence "
        "FILE instead of TEXT, one motion (T, 22, 3) of the file's prompts in order.",
    ),
    "caption": (
        "backend.cli.caption",
        "caption a motion (needs an m2t stage)",
        "Print a caption of FILE.npy: joints (T, 22, 3), one line per motion of joints (M, T, 22, 3), "
        "or features (T, 263). Clips past 196 frames are cut to their first 196.",
    ),
}

# The command that writes bundles reads training's run folders, so it lives with training.
BUNDLE_MOVED = "`python -m backend bundle` moved to `python -m training bundle` (same arguments)"


class UserError(Exception):
    """Printed as one line, exit code 2."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only `command`'s module is imported (all commands are listed in --help)."""
    parser = argparse.ArgumentParser(
        prog="python -m backend", description="LaMP backend: bundles, motion search, the local service."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text, description) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=description or help_text)
        if name == command:
            module = importlib.import_module(module_name)
            module.add_arguments(command_parser)
            command_parser.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    from backend.bundle import BundleError
    from backend.library import LibraryError
    from backend.models.lamp import BertFolderError

    argv = sys.argv[1:] if argv is None else argv
    command = next((arg for arg in argv if not arg.startswith("-")), None)
    if command == "bundle":
        print(f"error: {BUNDLE_MOVED}", file=sys.stderr)  # before parsing: its options are not the backend's
        return 2
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    try:
        return int(args._module.run(args) or 0)
    except (UserError, BundleError, LibraryError, BertFolderError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
