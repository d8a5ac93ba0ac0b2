"""Nightly reprocessing: a Prefect deployment `ivmp-nightly/nightly` on a cron schedule from config.

Each night the flow reruns the selected stored runs from one stage with fixed overrides, exactly
as `ivmp rerun RUN --from STAGE --set ...` does (`flows.rerun.rerun_run`), records parent ->
new run in a Prefect markdown artifact and in the store (`nightly/<flow run id>/summary.json`),
carries on past a run that fails and ends Failed if any did. `ivmp nightly serve` keeps the
deployment served (the process must stay running); `ivmp nightly run-now` runs the same flow
once, now. With `pool` set, each run is a child flow run on that Prefect work pool, run by
`ivmp nightly worker` processes on any machine that mounts the store (docs/nightly.md);
`ivmp nightly deploy` registers the pool, the child deployment and the crash detection.

Config (configs/nightly.toml; every key optional, defaults in `NightlyConfig`):
  cron, timezone   when to run (5-field cron, IANA time zone)
  from_stage       first stage recomputed; the stages upstream of it are reused
  select, limit    "latest" = the `limit` newest complete original runs (not reruns, not
                   sweeps, so the nightly never reprocesses its own output), or a list of run ids
  set              `--set` overrides applied to every rerun
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from typing import TYPE_CHECKING, Any

from flows.cli.arguments import add_store_argument

if TYPE_CHECKING:
    from flows.nightly_config import NightlyConfig

NAME = "nightly"
HELP = "nightly reprocessing: serve (on its cron) | run-now | deploy (work pool) | worker"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["serve", "run-now", "deploy", "worker"])
    p.add_argument("--config", metavar="FILE", help="nightly TOML (default: configs/nightly.toml)")
    p.add_argument("--json", action="store_true", help="run-now, deploy: print one JSON object")
    p.add_argument("--name", metavar="NAME", help="worker: its name (default: host-pid)")
    p.add_argument(
        "--limit", type=int, default=1, metavar="N", help="worker: flow runs at once (default 1)"
    )
    add_store_argument(p)


def _worker(args: argparse.Namespace, config: NightlyConfig) -> int:
    """`ivmp nightly worker`: a Prefect process worker polling the pool, in this process."""
    from ivmp_core.errors import InputError
    from tasks.storage.ledger import check_store
    from tasks.storage.store import Store

    if config.pool is None:
        raise InputError(f"{args.config or 'configs/nightly.toml'}: no `pool` to poll (set pool)")
    if not 1 <= args.limit <= 64:
        raise InputError(f"--limit {args.limit}: expected 1-64 flow runs at once")
    store = check_store(str(Store().root.resolve()))  # this machine must see the shared store
    from flows.server import use_server

    info = use_server(progress=True)
    name = args.name or f"{socket.gethostname()}-{os.getpid()}"
    env = {
        **os.environ,
        "IVMP_STORE": str(store.root),
        "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(config.heartbeat_s),
        # Poll every 5 s (Prefect's default 10 s idles a worker between short reruns).
        "PREFECT_WORKER_QUERY_SECONDS": os.environ.get("PREFECT_WORKER_QUERY_SECONDS", "5"),
        # A worker's log is its operator's only view: say what it picks up and why it fails.
        "PREFECT_LOGGING_LEVEL": os.environ.get("IVMP_WORKER_LOG_LEVEL", "INFO"),
        "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": os.environ.get("IVMP_WORKER_LOG_LEVEL", "INFO"),
    }
    print(
        f"nightly worker {name}: polling pool {config.pool} at {info.api_url}, {args.limit} run(s)"
        f" at once; store {store.root}",
        file=sys.stderr,
        flush=True,
    )
    cmd = [sys.executable, "-m", "prefect", "worker", "start", "--pool", config.pool]
    cmd += ["--type", "process", "--limit", str(args.limit), "--name", name]
    os.execve(sys.executable, cmd, env)  # signals reach the worker itself; never returns


def run(args: argparse.Namespace) -> int:
    """`ivmp nightly serve|run-now|deploy|worker [--config FILE] [--json]`."""
    from flows.cli.output import print_json
    from flows.nightly_config import DEPLOYMENT_NAME, FLOW_NAME, load_nightly
    from ivmp_core.errors import InputError

    config = load_nightly(args.config)
    if args.action == "worker":
        return _worker(args, config)
    if args.action == "deploy" and config.pool is None:
        raise InputError(f"{args.config or 'configs/nightly.toml'}: no `pool` to deploy to")
    from flows.server import use_server
    from tasks.storage.store import Store

    info = use_server(progress=not args.json)
    if config.pool is not None and args.action in ("deploy", "serve"):  # run-now: the flow does
        from flows.nightly_pool import deploy

        out = deploy(config)
        if args.action == "deploy":
            if args.json:
                print_json(out)
            else:
                print(
                    f"deployed {out['deployment']} on work pool {out['pool']} (concurrency"
                    f" {out['concurrency']}) at {info.api_url}; crash detection: automation"
                    f" {out['automation']!r}; start workers with `ivmp nightly worker`"
                )
            return 0
    params = {"store_root": str(Store().root.resolve()), "settings": config.model_dump(mode="json")}
    from flows.nightly_flow import nightly_flow

    if args.action == "run-now":
        state: Any = nightly_flow(**params, quiet=args.json, return_state=True)  # a State
        rows = state.result(raise_on_failure=False)
        if isinstance(rows, BaseException):  # e.g. no worker polled the pool in time
            raise rows
        if args.json:
            print_json({"state": state.name, "runs": rows})
        else:
            for r in rows:
                tail = r.get("run_id") or f"FAILED: {r.get('error')}"
                tries = (
                    f" ({len(r['attempts'])} attempts)" if len(r.get("attempts", [])) > 1 else ""
                )
                print(f"{r['parent_run']} -> {tail}{tries}")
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
        entrypoint_type=EntrypointType.MODULE_PATH,  # flows.nightly_flow:nightly_flow, importable
        print_starting_message=False,
    )
    print("nightly: stopped serving", file=sys.stderr, flush=True)
    return 0
