"""`ivmp runs`: the runs in the store, with their status."""

from __future__ import annotations

import argparse
from typing import Any

from flows.cli.arguments import add_store_argument

NAME = "runs"
HELP = "list the runs in the store"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true")
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    from flows.cli.output import print_json
    from flows.run_summary import run_status
    from tasks.storage.store import Store, StoreError

    store = Store()
    rows: list[dict[str, Any]] = []
    for run_id in store.list_runs():
        try:
            rec = store.read_run(run_id)
        except StoreError:
            rows.append({"run_id": run_id, "status": "unreadable"})
            continue
        rows.append(
            {
                "run_id": run_id,
                "pipeline": rec.get("pipeline"),
                "status": run_status(rec),
                "parent_run": rec.get("parent_run"),
                "stages": list(rec.get("stages", {})),
            }
        )
    if args.json:
        print_json(rows)
    else:
        for r in rows:
            print(
                f"{r['run_id']}  {r.get('pipeline', '?'):<10} {r.get('status', '?'):<9} "
                f"{','.join(r.get('stages', []))}"
            )
    return 0
