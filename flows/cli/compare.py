"""`ivmp compare RUN RUN... | RUN --reference FILE` (contract 11): the comparisons are
`flows.compare`'s."""

from __future__ import annotations

import argparse

from flows.cli.arguments import add_store_argument

NAME = "compare"
HELP = "repeatability of runs of one panel, or a run against a reference instrument CSV"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", metavar="RUN_ID")
    p.add_argument(
        "--reference", metavar="FILE", help="CSV target_id,x_mm,y_mm,z_mm[,sx_mm,sy_mm,sz_mm]"
    )
    p.add_argument(
        "--draws", type=int, default=200, help="Monte Carlo draws for the flatness uncertainty"
    )
    p.add_argument("--json", action="store_true")
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flows.cli.output import print_json, print_reference, print_repeatability
    from flows.compare import compare_reference, compare_runs
    from ivmp_core.errors import InputError
    from ivmp_core.flatness.uncertainty import UncertaintyParams
    from tasks.storage.store import Store

    store = Store()
    if args.reference:
        if len(args.runs) != 1:
            raise InputError("compare --reference takes exactly one run")
        if not 50 <= args.draws <= 200_000:
            raise InputError(f"--draws {args.draws}: between 50 and 200000")
        params = UncertaintyParams(draws=args.draws, adaptive=False)  # exactly --draws
        out = compare_reference(store, args.runs[0], Path(args.reference), params)
        (print_json if args.json else print_reference)(out)
    else:
        if len(args.runs) < 2:
            raise InputError("compare needs at least 2 runs (or one run and --reference FILE)")
        out = compare_runs(store, args.runs)
        (print_json if args.json else print_repeatability)(out)
    return 0
