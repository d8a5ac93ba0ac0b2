"""The Prefect flow `ivmp-nightly` (see flows.nightly for the config and the CLI verb).

Imported only after `use_server` has pointed Prefect at the server.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from prefect import flow
from prefect.artifacts import create_markdown_artifact
from prefect.states import Completed, Failed

from flows.commands import rerun_run
from flows.compare import changes_from_parent
from flows.config import build
from flows.nightly_config import FLOW_NAME, NightlyConfig, select_runs
from flows.server import flow_run_link
from tasks.store import Store

ARTIFACT_KEY = "ivmp-nightly"


def _markdown(config: NightlyConfig, rows: list[dict[str, Any]]) -> str:
    lines = [
        f"# IVMP nightly: rerun from `{config.from_stage}` with `{' '.join(config.set) or '-'}`",
        "",
        "| parent run | new run | status | flatness (exact MZ) mm | changed beyond tolerance |"
        " error |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        flat = f"{r['flatness_mm']:.6f}" if r.get("flatness_mm") is not None else ""
        err = (r.get("error") or "").replace("|", "\\|")
        changed = "<br>".join(r.get("changes") or []).replace("|", "\\|") or "nothing"
        if r["status"] == "failed":
            changed = ""
        lines.append(
            f"| {r['parent_run']} | {r.get('run_id') or ''} | {r['status']} | {flat} | {changed}"
            f" | {err} |"
        )
    if not rows:
        lines.append("| (no runs selected) | | | | | |")
    tol = config.tolerances
    lines += [
        "",
        f"Tolerances: flatness {tol.flatness_mm} mm, coordinates {tol.coordinate_mm} mm,"
        f" QA gate verdicts {'checked' if tol.qa_gates else 'not checked'}.",
    ]
    return "\n".join(lines)


@flow(name=FLOW_NAME, log_prints=False)
def nightly_flow(store_root: str, settings: dict[str, Any], quiet: bool = False) -> Any:
    """Rerun every selected run; returns one row per run (a Failed state if any failed)."""
    if not quiet:
        print(f"Prefect flow run nightly: {flow_run_link()['url']}", file=sys.stderr, flush=True)
    os.environ["IVMP_STORE"] = store_root  # rerun_run and the store read it
    config = build(NightlyConfig, settings, "nightly flow parameters")
    rows: list[dict[str, Any]] = []
    for parent in select_runs(config):
        try:
            out = rerun_run(parent, config.from_stage, list(config.set), quiet=True)
            try:
                changes = changes_from_parent(Store(), parent, out["run_id"], config.tolerances)
            except Exception as exc:  # the rerun itself succeeded: say why it was not compared
                changes = [f"not compared with the parent: {' '.join(str(exc).split())}"]
            rows.append(
                {
                    "parent_run": parent,
                    "run_id": out["run_id"],
                    "status": "changed" if changes else "complete",
                    "flatness_mm": out.get("flatness_mm"),
                    "changes": changes,
                }
            )
        except Exception as exc:  # one bad run must not stop the others
            msg = " ".join(str(exc).split()) or type(exc).__name__
            rows.append({"parent_run": parent, "run_id": None, "status": "failed", "error": msg})
    create_markdown_artifact(
        key=ARTIFACT_KEY,
        markdown=_markdown(config, rows),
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
