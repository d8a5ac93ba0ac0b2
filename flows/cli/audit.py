"""`ivmp audit RUN_ID [--recompute]` (contracts 5, 12): the checks are `flows.audit`'s."""

from __future__ import annotations

import argparse

from flows.cli.arguments import add_store_argument

NAME = "audit"
HELP = "verify every file and the lineage of a stored run"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument(
        "--recompute",
        action="store_true",
        help="also recompute the flatness from the stored points",
    )
    p.add_argument("--json", action="store_true")
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flows.audit import audit_checks, audit_run
    from flows.cli.output import EXIT_AUDIT_FAILED, print_json
    from tasks.storage.store import Store

    store = Store()
    problems, n_files = audit_run(store, args.run_id, audit_checks(args.recompute))
    if args.json:
        print_json(
            {
                "run_id": args.run_id,
                "ok": not problems,
                "files_verified": n_files,
                "problems": problems,
            }
        )
    elif problems:
        for p in problems:
            print(p)
        print(f"audit FAILED: run {args.run_id}: {len(problems)} problem(s)")
    else:
        print(
            f"audit OK: run {args.run_id}: {n_files} files match their manifests; lineage complete "
            f"({Path(store.run_dir(args.run_id))})"
        )
    return EXIT_AUDIT_FAILED if problems else 0
