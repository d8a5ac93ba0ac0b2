"""Arguments several verbs share: the stage store and the task runner."""

from __future__ import annotations

import argparse


def add_store_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--store", metavar="DIR", help="stage store root (default: $IVMP_STORE or ./artifacts)"
    )


def add_runner_arguments(p: argparse.ArgumentParser) -> None:
    """`--runner/--address` of the verbs that run the inspection pipeline (`flows/task_runners.py`)."""
    p.add_argument(
        "--runner",
        choices=["threads", "processes", "dask"],
        default="threads",
        help="where per-image work runs (processes: every core; dask: a cluster)",
    )
    p.add_argument(
        "--address", metavar="tcp://host:port", help="Dask scheduler (with --runner dask)"
    )
