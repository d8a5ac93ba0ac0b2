"""The `ivmp` command line: the parser built from the verb modules, and dispatch; no algorithms.

Each verb is one module of this package (`NAME`, `HELP`, `add_arguments(parser)`, `run(args)`),
listed in `VERBS` in the order `ivmp --help` shows them. A verb module imports only argparse at
its top: heavy packages (Prefect, pycolmap, OpenCV) are imported inside `run`, so
`ivmp flatness FILE` starts fast. Every expected failure is one line on stderr and exit code 2;
an unexpected one is one line too (set IVMP_DEBUG=1 for the traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from flows.cli import (
    audit,
    calibrate,
    compare,
    demo,
    extract,
    flatness,
    network,
    nightly,
    plan,
    reprocess,
    rerun,
    runs,
    server,
    sim,
    sweep,
)
from flows.cli.output import EXIT_BAD_INPUT

VERBS = (
    flatness,
    network,
    demo,
    plan,
    reprocess,
    rerun,
    audit,
    sweep,
    extract,
    calibrate,
    runs,
    compare,
    nightly,
    server,
    sim,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ivmp",
        description="IVMP: photogrammetric flatness inspection of large surfaces from a mobile platform.",
    )
    parser.add_argument(
        "--version", action="store_true", help="print the software version and exit"
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb in VERBS:
        p = sub.add_parser(verb.NAME, help=verb.HELP)
        verb.add_arguments(p)
        p.set_defaults(run=verb.run)
    return parser


# Errors whose message is meant for the user as it stands (matched by class name so that this
# module imports nothing heavy).
_USER_ERRORS = {
    "InputError",
    "ConfigError",
    "StoreError",
    "ServerError",
    "SchemaError",
    "DeviceError",
    "NotBuiltError",
    "FileNotFoundError",
    "Timeout",
}


def _is_user_error(exc: BaseException) -> bool:
    return any(c.__name__ in _USER_ERRORS for c in type(exc).__mro__)


def _server_lost(exc: BaseException, msg: str) -> str | None:
    """One line for a Prefect API that stopped answering (`ivmp server stop` during a verb,
    before its run's server watch was on: `flows.server_watch`), else None."""
    if "Failed to reach API" not in msg and type(exc).__name__ not in ("ConnectError",):
        return None
    url = os.environ.get("PREFECT_API_URL", "the Prefect server")
    return (
        f"the Prefect server at {url} stopped answering; what is stored is kept: "
        "`ivmp server start`, then `ivmp runs` and `ivmp rerun RUN --from STAGE` to finish a run"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from importlib.metadata import version

        print(f"ivmp {version('ivmp')}")
        return 0
    if not args.verb:
        parser.print_help()
        return EXIT_BAD_INPUT
    if getattr(args, "store", None):
        store = Path(args.store)
        if store.exists() and not store.is_dir():
            print(f"ivmp: error: --store {store}: is a file, not a directory", file=sys.stderr)
            return EXIT_BAD_INPUT
        os.environ["IVMP_STORE"] = str(store.resolve())
    try:
        return int(args.run(args))
    except KeyboardInterrupt:
        print("ivmp: interrupted; completed stages are kept in the store", file=sys.stderr)
        return 130
    except Exception as exc:  # the one place that turns failures into one line
        if os.environ.get("IVMP_DEBUG"):
            raise
        msg = " ".join(str(exc).split()) or type(exc).__name__
        if _is_user_error(exc):
            print(f"ivmp: error: {msg}", file=sys.stderr)
            return EXIT_BAD_INPUT
        if (lost := _server_lost(exc, msg)) is not None:
            print(f"ivmp: error: {lost}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(
            f"ivmp: internal error: {type(exc).__name__}: {msg} (IVMP_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1
