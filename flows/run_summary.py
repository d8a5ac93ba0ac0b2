"""What a stored run says, read back: a stage's summary with the run's verdict, the run's status,
what `ivmp reprocess --json` prints. No Prefect, no server."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def stage_summary(record: dict[str, Any], stage: str) -> dict[str, Any]:
    from tasks.storage.store import Store

    store = Store()
    ref = store.ref_from_run(record, stage)
    summary = json.loads((Path(ref.dir) / "summary.json").read_text())
    summary["run_id"] = record["run_id"]
    summary["run_dir"] = str(store.run_dir(record["run_id"]))
    if "report" in record["stages"]:
        summary["report"] = str(Path(store.ref_from_run(record, "report").dir) / "report.html")
        report = json.loads((Path(summary["report"]).parent / "report.json").read_text())
        v = report["verdict"]
        # Contract 16: PASS | FAIL | NOT PROVEN with a tolerance; the status says why not else.
        summary["verdict"] = v.get("verdict")
        summary["verdict_status"] = v["status"]
        summary["verdict_reason"] = v.get("reason")  # absent in reports stored before it
        summary["decision_rule"] = report.get("decision_rule")
        summary["tolerance_mm"] = report.get("tolerance_mm")
        summary["interval_validated"] = report.get("interval_validated", True)
        if report.get("interval_note"):
            summary["interval_note"] = report["interval_note"]
    summary["prefect_flow_run_url"] = (record.get("prefect_flow_run") or {}).get("url")
    return summary


def run_status(record: dict[str, Any]) -> str:
    """The recorded status, or "interrupted" for a "running" run whose process is gone
    (killed with SIGKILL, or the machine went down): nothing will ever finish it."""
    import os
    import socket

    status = str(record.get("status"))
    pid = record.get("pid")
    if status != "running" or not isinstance(pid, int) or pid <= 0:
        return status
    if record.get("host") not in (None, socket.gethostname()):
        return status  # another machine's process: cannot tell from here
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "interrupted"
    except PermissionError:
        pass  # alive, another user's
    return status


def reprocess_output(record: dict[str, Any], n_images: int) -> dict[str, Any]:
    """What `reprocess --json` prints (contract 13): the run and, when it got that far, every key
    of its flatness summary (flatness, uncertainty, verdict, report path, `excluded_target_ids`,
    `scale`), as `demo --json` does."""
    from tasks.storage.store import Store

    store = Store()
    out: dict[str, Any] = {
        "run_id": record["run_id"],
        "run_dir": str(store.run_dir(record["run_id"])),
        "stages": record["stages"],
        "n_images": n_images,
    }
    if "flatness" in record["stages"]:
        summary = stage_summary(record, "flatness")
        out = {**summary, **out}
        out.setdefault("excluded_target_ids", [])
        out.setdefault("scale", None)
    return out
