"""The Prefect flow `ivmp-nightly` (its config: flows.nightly_config; its verb: flows.cli.nightly).

Imported only after `use_server` has pointed Prefect at the server.
"""

from __future__ import annotations

import os
import sys
import uuid
from datetime import UTC, datetime
from typing import Any

from prefect import flow
from prefect.artifacts import create_markdown_artifact
from prefect.states import Completed, Failed

from flows.config import build
from flows.nightly_child import reprocess
from flows.nightly_config import FLOW_NAME, NightlyConfig, select_runs
from flows.server import flow_run_link
from tasks.storage.ledger import NightlyLedger
from tasks.storage.store import Store

ARTIFACT_KEY = "ivmp-nightly"


def _markdown(config: NightlyConfig, rows: list[dict[str, Any]]) -> str:
    lines = [
        f"# IVMP nightly: rerun from `{config.from_stage}` with `{' '.join(config.set) or '-'}`",
        "",
        "| parent run | new run | status | flatness (exact MZ) mm | changed beyond tolerance |"
        " error | attempts |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        flat = f"{r['flatness_mm']:.6f}" if r.get("flatness_mm") is not None else ""
        err = (r.get("error") or "").replace("|", "\\|")
        changed = "<br>".join(r.get("changes") or []).replace("|", "\\|") or "nothing"
        if r["status"] == "failed":
            changed = ""
        lines.append(
            f"| {r['parent_run']} | {r.get('run_id') or ''} | {r['status']} | {flat} | {changed}"
            f" | {err} | {_attempts(r) or 'in process'} |"
        )
    if not rows:
        lines.append("| (no runs selected) | | | | | | |")
    tol = config.tolerances
    lines += [
        "",
        f"Tolerances: flatness {tol.flatness_mm} mm, coordinates {tol.coordinate_mm} mm,"
        f" QA gate verdicts {'checked' if tol.qa_gates else 'not checked'}.",
    ]
    return "\n".join(lines)


def _attempts(outcome: dict[str, Any]) -> str:
    return ", ".join(
        f"{a['state'].lower()} ({a['flow_run_id'][:8]})" for a in outcome.get("attempts", [])
    )


def _in_process(
    store_root: str, nightly_id: str, stamp: str, parents: list[str], config: NightlyConfig
) -> dict[str, dict[str, Any]]:
    """Today's single-machine nightly: every rerun in this flow run's process."""
    outcomes: dict[str, dict[str, Any]] = {}
    for parent in parents:
        try:
            reprocess(store_root, nightly_id, stamp, parent, config)
            outcomes[parent] = {"state": "COMPLETED"}
        except Exception as exc:  # the store itself: named in the row
            outcomes[parent] = {"state": "FAILED", "message": " ".join(str(exc).split())}
    return outcomes


@flow(name=FLOW_NAME, log_prints=False)
def nightly_flow(store_root: str, settings: dict[str, Any], quiet: bool = False) -> Any:
    """Rerun every selected run once; returns one row per run (a Failed state if any failed).

    With `pool` in the config each run is a child flow run on that work pool
    (flows.nightly_pool), else all run in this process. Either way every rerun's outcome is
    recorded once in the store's nightly ledger (tasks.storage.ledger) and the summary lists each
    selected run exactly once: `nightly/<flow run id>/summary.json` and artifact `ivmp-nightly`.
    """
    link = flow_run_link()
    if not quiet:
        print(f"Prefect flow run nightly: {link['url']}", file=sys.stderr, flush=True)
    os.environ["IVMP_STORE"] = store_root  # select_runs, rerun_run and the store read it
    config = build(NightlyConfig, settings, "nightly flow parameters")
    nightly_id = str(link["id"] or uuid.uuid4())
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    parents = list(dict.fromkeys(select_runs(config)))  # a run listed twice is rerun once
    if config.pool is not None:
        from flows.nightly_pool import deploy, dispatch

        deploy(config)  # idempotent: tonight's config (concurrency, crash window) applies
        outcomes = dispatch(config, store_root, nightly_id, stamp, parents)
    else:
        outcomes = _in_process(store_root, nightly_id, stamp, parents, config)
    ledger = NightlyLedger(Store(store_root), nightly_id)
    records = ledger.records()
    rows: list[dict[str, Any]] = []
    for parent in parents:
        outcome = outcomes.get(parent, {})
        row = records.get(parent) or {
            "parent_run": parent,
            "run_id": None,
            "status": "failed",
            "error": f"no result recorded: {outcome.get('state', 'not run').lower()}"
            + (f" ({outcome['message']})" if outcome.get("message") else ""),
        }
        if "attempts" in outcome:
            row = {**row, "attempts": outcome["attempts"]}
        rows.append(row)
    summary_path = ledger.write_summary(
        {
            "nightly_id": nightly_id,
            "started_utc": stamp,
            "pool": config.pool,
            "from_stage": config.from_stage,
            "set": list(config.set),
            "runs": rows,
        }
    )
    create_markdown_artifact(
        key=ARTIFACT_KEY,
        markdown=_markdown(config, rows) + f"\n\nSummary: `{summary_path}`",
        description=f"nightly rerun of {len(rows)} run(s) from {config.from_stage}",
    )
    failed = [r["parent_run"] for r in rows if r["status"] == "failed"]
    changed = [
        f"{r['parent_run']} -> {r['run_id']}: {'; '.join(r['changes'])}"
        for r in rows
        if r.get("changes")
    ]
    if failed or changed:
        parts = (
            [f"{len(failed)} of {len(rows)} reruns failed: {', '.join(failed)}"] if failed else []
        )
        parts += [f"changed beyond tolerance: {c}" for c in changed]
        return Failed(message=" | ".join(parts), data=rows)
    return Completed(
        message=f"{len(rows)} run(s) rerun, nothing changed beyond tolerance", data=rows
    )
