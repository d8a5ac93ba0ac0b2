"""One source run's nightly rerun: the child flow `ivmp-nightly-rerun` that a worker runs.

The nightly parent (flows.nightly_flow) starts one child flow run per selected stored run, on a
work pool (flows.nightly_pool) or in its own process. A child checks that it can reach the
store, reruns the run with the run id derived from (nightly flow run, source run), compares
the rerun with its parent and writes the ledger record (tasks.storage.ledger) exactly once; a retried
child whose earlier attempt wrote the record returns that record untouched.

Imported only after `use_server` (CLI) or by a worker's flow-run process (Prefect env set).
"""

from __future__ import annotations

import os
import socket
from typing import Any

from prefect import flow

from flows.config import build
from flows.nightly_config import CHILD_FLOW_NAME, NightlyConfig
from tasks.storage.ledger import NightlyLedger, check_store, rerun_run_id


def reprocess(
    store_root: str, nightly_id: str, stamp: str, parent: str, config: NightlyConfig
) -> dict[str, Any]:
    """Rerun `parent` once for nightly flow run `nightly_id`; its ledger record (a row)."""
    from flows.compare import changes_from_parent
    from flows.rerun import rerun_run

    store = check_store(store_root)
    os.environ["IVMP_STORE"] = str(store.root)  # rerun_run and the stages read it
    ledger = NightlyLedger(store, nightly_id)
    done = ledger.read(parent)
    if done is not None:  # an earlier attempt got this far before it was cut off
        return done
    row: dict[str, Any]
    try:
        run_id = rerun_run_id(nightly_id, stamp, parent)
        out = rerun_run(parent, config.from_stage, list(config.set), quiet=True, run_id=run_id)
        try:
            changes = changes_from_parent(store, parent, out["run_id"], config.tolerances)
        except Exception as exc:  # the rerun itself succeeded: say why it was not compared
            changes = [f"not compared with the parent: {' '.join(str(exc).split())}"]
        row = {
            "parent_run": parent,
            "run_id": out["run_id"],
            "status": "changed" if changes else "complete",
            "flatness_mm": out.get("flatness_mm"),
            "changes": changes,
        }
    except Exception as exc:  # one bad run must not stop the others
        msg = " ".join(str(exc).split()) or type(exc).__name__
        row = {"parent_run": parent, "run_id": None, "status": "failed", "error": msg}
    row["host"] = socket.gethostname()
    stored, _ = ledger.record(parent, row)
    return stored


@flow(name=CHILD_FLOW_NAME, log_prints=False)
def nightly_child_flow(
    store_root: str, nightly_id: str, stamp: str, parent_run: str, settings: dict[str, Any]
) -> dict[str, Any]:
    """Rerun one stored run for nightly flow run `nightly_id` (see the module docstring)."""
    config = build(NightlyConfig, settings, "nightly child parameters")
    return reprocess(store_root, nightly_id, stamp, parent_run, config)
