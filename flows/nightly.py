"""Nightly reprocessing: a Prefect deployment `ivmp-nightly/nightly` on a cron schedule from config.

Each night the flow reruns the selected stored runs from one stage with fixed overrides, exactly
as `ivmp rerun RUN --from STAGE --set ...` does (`flows.commands.rerun_run`), records parent ->
new run in a Prefect markdown artifact, carries on past a run that fails and ends Failed if any
did. `ivmp nightly serve` keeps the deployment served (the process must stay running);
`ivmp nightly run-now` runs the same flow once, now.

Config (configs/nightly.toml; every key optional, defaults in `NightlyConfig`):
  cron, timezone   when to run (5-field cron, IANA time zone)
  from_stage       first stage recomputed; the stages upstream of it are reused
  select, limit    "latest" = the `limit` newest complete original runs (not reruns, not
                   sweeps, so the nightly never reprocesses its own output), or a list of run ids
  set              `--set` overrides applied to every rerun
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from flows.cli import _print_json
from flows.nightly_config import DEPLOYMENT_NAME, FLOW_NAME, load_nightly


def nightly_command(args: argparse.Namespace) -> int:
    """`ivmp nightly serve|run-now [--config FILE] [--json]`."""
    config = load_nightly(args.config)
    from flows.server import use_server
    from tasks.store import Store

    info = use_server(progress=not args.json)
    params = {"store_root": str(Store().root), "settings": config.model_dump(mode="json")}
    from flows.nightly_flow import nightly_flow

    if args.action == "run-now":
        state: Any = nightly_flow(**params, quiet=args.json, return_state=True)  # a State
        rows = state.result(raise_on_failure=False)
        if args.json:
            _print_json({"state": state.name, "runs": rows})
        else:
            for r in rows:
                tail = r.get("run_id") or f"FAILED: {r.get('error')}"
                print(f"{r['parent_run']} -> {tail}")
            print(f"nightly {state.name.lower()}: {len(rows)} run(s)")
        return 0 if state.is_completed() else 1
    from prefect.schedules import Cron
    from prefect.types.entrypoint import EntrypointType

    print(
        f"serving {FLOW_NAME}/{DEPLOYMENT_NAME} (cron {config.cron!r} {config.timezone}) against "
        f"{info.api_url}; store {params['store_root']}; stop with Ctrl-C or SIGTERM",
        file=sys.stderr,
        flush=True,
    )
    nightly_flow.serve(
        name=DEPLOYMENT_NAME,
        schedules=[Cron(config.cron, timezone=config.timezone)],
        parameters=params,
        paused=False,  # a restart re-activates the schedule the last shutdown paused
        description="IVMP nightly reprocessing (configs/nightly.toml)",
        entrypoint_type=EntrypointType.MODULE_PATH,  # flows.nightly:nightly_flow, importable
        print_starting_message=False,
    )
    print("nightly: stopped serving", file=sys.stderr, flush=True)
    return 0
