"""Command dispatch for `python -m training`.

Each command lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`.
Only the chosen command's module is imported, so light commands do not pay for torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "corpus": ("training.cli.corpus", "generate the embedded motion-language corpus"),
    "data": ("training.cli.data", "convert a real data set (bandai-namco) or merge data folders (mix)"),
    "preview": ("training.cli.preview", "render a stick-figure film strip of a clip"),
    "vq": ("training.cli.vq", "train the motion VQ-VAE (stage 1)"),
    "lamp": ("training.cli.lamp", "train LaMP language-motion pretraining on a frozen VQ-VAE (stage 2)"),
    "t2m": ("training.cli.t2m", "train the LaMP-T2M masked token transformer on frozen VQ and LaMP runs (stage 3)"),
    "guidance": ("training.cli.guidance", "choose a trained T2M run's default guidance on the validation split"),
    "m2t": ("training.cli.m2t", "train the LaMP-M2T captioner (LLM + LoRA) on a frozen LaMP run (stage 4)"),
    "bundle": ("training.cli.bundle", "write a model bundle from the stage runs (vq, lamp, optional t2m and m2t)"),
    "pipeline": ("training.cli.pipeline", "corpus, the four stages, their evaluations and the bundle, resumable"),
    "ablation": ("training.cli.ablation", "the Table 6 ablation of the T2M condition on frozen VQ and LaMP runs"),
    "calibrate": (
        "training.cli.calibrate",
        "choose a bundle's 'may not know this motion' and 'no close match' "
        "thresholds on held-out data and write them into the bundle",
    ),
    "report": ("training.cli.report", "docs/results.md and plots from a pipeline bundle's evaluations"),
    "eval": ("training.cli.eval", "evaluate a trained stage: vq, ..."),
}


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2."""


# A training stopped by Ctrl-C or SIGTERM saved its checkpoint and weights but did not finish: it
# exits as an interrupted program does (128 + SIGINT), so scripts and the pipeline, which records a
# step as done on exit code 0, do not take the partial run for a finished one.
INTERRUPTED_EXIT_CODE = 130


def training_exit_code(stop_reason: str) -> int:
    """0 for a finished run or a limit the user set (--max-steps, --max-minutes); 130 if interrupted."""
    return INTERRUPTED_EXIT_CODE if stop_reason == "interrupted" else 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only `command`'s module is imported (all commands are listed in --help)."""
    parser = argparse.ArgumentParser(
        prog="python -m training",
        description="Make the embedded corpus, train and evaluate the LaMP stages.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            module = importlib.import_module(module_name)
            module.add_arguments(command_parser)
            command_parser.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((arg for arg in argv if not arg.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args._module.run(args) or 0)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # the file system said no (full disk, no permission, a folder for a file)
        print(f"error: {_file_system_message(error)}", file=sys.stderr)
        return 2
    except Exception as error:
        if type(error).__name__ != "SafetensorError":  # safetensors' own I/O errors (e.g. "File too large")
            raise
        print(f"error: a weights file could not be written or read: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _file_system_message(error: OSError) -> str:
    reason = error.strerror or str(error)
    name = error.filename if error.filename is not None else None
    return f"{name}: {reason}" if name is not None else reason
