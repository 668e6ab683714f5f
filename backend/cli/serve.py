"""`python -m backend serve`: the local HTTP service (loopback only)."""

from __future__ import annotations

import argparse

from backend.cli.common import add_precision
from backend.cli.main import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0, help="0 picks a free port")
    parser.add_argument("--bundle")
    parser.add_argument("--library-root", help="folder whose sub-folders are the libraries served by name")
    parser.add_argument(
        "--no-batching",
        action="store_true",
        help="run each generate request alone (default: merge simultaneous ones into one pass)",
    )
    add_precision(parser)
    parser.add_argument(
        "--parent-pid", type=int, help="also exit when this process ends (the launching process is always watched)"
    )


def run(args: argparse.Namespace) -> int:
    from backend.service.process import HostNotAllowed, serve

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be 0 (any free port) to 65535; got {args.port}")
    try:
        return serve(
            host=args.host,
            port=args.port,
            bundle=args.bundle,
            libraries=args.library_root,
            batching=not args.no_batching,
            parent_pid=args.parent_pid,
            precision=args.precision,
        )
    except (HostNotAllowed, ValueError) as error:
        raise UserError(str(error)) from None
    except OSError as error:  # e.g. the port is taken
        raise UserError(f"cannot listen on {args.host} port {args.port}: {error.strerror or error}") from None
