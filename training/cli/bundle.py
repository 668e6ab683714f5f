"""`python -m training bundle`: write a model bundle (backend/bundle.py's format) from stage runs
and print what it holds (training.bundle_writer; the pipeline's bundle step does the same)."""

from __future__ import annotations

import argparse
import json

from training.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vq", required=True, help="Stage 1 (VQ-VAE) run directory")
    parser.add_argument("--lamp", required=True, help="Stage 2 (LaMP) run directory")
    parser.add_argument("--t2m", help="Stage 3 (text-to-motion) run directory")
    parser.add_argument("--m2t", help="Stage 4 (captioner) run directory")
    parser.add_argument("--out", required=True, help="the new bundle folder")


def run(args: argparse.Namespace) -> int:
    from backend.bundle import BundleError
    from backend.models.lamp import BertFolderError
    from training.bundle_writer import write_bundle

    try:
        bundle = write_bundle(args.out, vq_run=args.vq, lamp_run=args.lamp, t2m_run=args.t2m, m2t_run=args.m2t)
    except (BundleError, BertFolderError) as error:
        raise UserError(str(error)) from None
    print(json.dumps(bundle.info(), indent=2))
    return 0
