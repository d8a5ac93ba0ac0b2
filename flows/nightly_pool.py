"""The nightly across machines: a Prefect work pool of type process, its child deployment, the
zombie-run automation, and the parent's dispatch of one child flow run per stored run.

- `deploy(config)`: the pool (created if missing, its concurrency limit set), the deployment
  `ivmp-nightly-rerun/rerun` on it (entrypoint a module path, so a worker on any machine with
  IVMP installed imports it; no code is uploaded), and the automation that marks a flow run
  Crashed when its heartbeats stop for `crash_after_s` (Prefect's documented zombie-run
  detection; the heartbeat period travels with the deployment's job environment).
- `dispatch(...)`: called inside the parent flow; starts the children, waits for them, starts a
  crashed child again after its backoff delay (a new flow run, the same parameters: the
  ledger and the derived run id make the retry idempotent), and says on stderr and in the
  flow's log when no worker polls the pool.

Imported only after `use_server` has pointed Prefect at the server.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, cast
from uuid import UUID

from prefect.client.orchestration import SyncPrefectClient, get_client
from prefect.client.schemas.objects import FlowRun
from prefect.exceptions import ObjectNotFound

from flows.nightly_config import CHILD_DEPLOYMENT_NAME, CHILD_FLOW_NAME, NightlyConfig
from ivmp_core.errors import InputError

CHILD_DEPLOYMENT = f"{CHILD_FLOW_NAME}/{CHILD_DEPLOYMENT_NAME}"
CHILD_ENTRYPOINT = "flows.nightly_child:nightly_child_flow"
ZOMBIE_AUTOMATION = "ivmp-nightly: mark flow runs without heartbeats Crashed"
POLL_S = 2.0
SUBMIT_TRIES = 4  # a flow run the server will not create is tried again after 5, 10, 20 s
_FINAL = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}


def _ensure_pool(client: SyncPrefectClient, config: NightlyConfig) -> None:
    from prefect.client.schemas.actions import WorkPoolCreate, WorkPoolUpdate

    name = str(config.pool)
    try:
        pool = client.read_work_pool(name)
    except ObjectNotFound:
        client.create_work_pool(
            WorkPoolCreate(name=name, type="process", concurrency_limit=config.concurrency)
        )
        return
    if pool.type != "process":
        raise InputError(f"work pool {name} is of type {pool.type!r}, expected 'process'")
    if pool.concurrency_limit != config.concurrency:
        client.update_work_pool(name, WorkPoolUpdate(concurrency_limit=config.concurrency))


def _ensure_automation(config: NightlyConfig, deployment_id: UUID) -> None:
    from prefect.automations import Automation
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture
    from prefect.events.schemas.events import ResourceSpecification

    wanted = Automation(
        name=ZOMBIE_AUTOMATION,
        description="IVMP nightly: a flow run whose heartbeats stop (its worker died) is Crashed",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={
                "prefect.flow-run.heartbeat",
                "prefect.flow-run.Completed",
                "prefect.flow-run.Failed",
                "prefect.flow-run.Cancelled",
                "prefect.flow-run.Crashed",
            },
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            # Only the child deployment's runs: every flow run beats (Prefect 3.9: every 180 s
            # by default), and a long demo must never be called a zombie by this window.
            match_related=ResourceSpecification(
                {
                    "prefect.resource.role": "deployment",
                    "prefect.resource.id": f"prefect.deployment.{deployment_id}",
                }
            ),
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=config.crash_after_s),
        ),
        actions=[
            ChangeFlowRunState(
                name="Crashed",
                state=StateType.CRASHED,
                force=False,
                message=f"no heartbeat for {config.crash_after_s:.0f} s: its worker died",
            )
        ],
    )
    try:
        existing = cast(Automation, Automation.read(name=ZOMBIE_AUTOMATION))
    except (ObjectNotFound, ValueError):
        existing = None
    if existing is not None:
        same = [(a.trigger, a.actions) for a in (existing, wanted)]
        if same[0] == same[1]:
            return  # recreating would drop the trigger's pending expectations
        existing.delete()
    wanted.create()


def deploy(config: NightlyConfig) -> dict[str, Any]:
    """Register the pool, the child deployment and the zombie automation (idempotent)."""
    if config.pool is None:
        raise InputError('nightly config has no `pool`: set pool = "NAME" to use workers')
    env = {"PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(config.heartbeat_s)}
    with get_client(sync_client=True) as client:
        _ensure_pool(client, config)
        flow_id = client.create_flow_from_name(CHILD_FLOW_NAME)
        deployment_id = client.create_deployment(
            flow_id=flow_id,
            name=CHILD_DEPLOYMENT_NAME,
            entrypoint=CHILD_ENTRYPOINT,
            work_pool_name=config.pool,
            job_variables={"env": env},
            pull_steps=[],
            description="IVMP nightly: one stored run's rerun (started by ivmp-nightly/nightly)",
        )
    _ensure_automation(config, deployment_id)
    return {
        "pool": config.pool,
        "deployment": CHILD_DEPLOYMENT,
        "deployment_id": str(deployment_id),
        "concurrency": config.concurrency,
        "automation": ZOMBIE_AUTOMATION,
    }


@dataclass
class _Child:
    parent_run: str
    attempts: list[dict[str, Any]] = field(default_factory=list)  # {flow_run_id, state, ...}
    retry_at: float | None = None  # monotonic time of the next attempt
    final: dict[str, Any] | None = None  # the last attempt's outcome once no retry is left
    submit_errors: int = 0  # the server refused to create an attempt's flow run


def _say(message: str, logger: Any) -> None:
    logger.warning(message)
    print(f"nightly: {message}", file=sys.stderr, flush=True)


def _worker_note(client: SyncPrefectClient, pool: str) -> str | None:
    """None when a worker polls `pool`, else what to tell the operator."""
    workers = client.read_workers_for_work_pool(pool)
    now = datetime.now(UTC)
    last = None
    for w in workers:
        beat = w.last_heartbeat_time
        if beat is None:
            continue
        window = 3 * float(w.heartbeat_interval_seconds or 30)
        if (now - beat).total_seconds() <= window:
            return None
        last = beat if last is None or beat > last else last
    since = f"since {last:%Y-%m-%d %H:%M:%S} UTC" if last else "ever"
    return (
        f"no worker polling pool {pool} {since}; start one with `ivmp nightly worker` on a"
        " machine that mounts the store"
    )


def _cancel(client: SyncPrefectClient, children: dict[str, _Child]) -> None:
    from prefect.states import Cancelled

    for c in children.values():
        if c.final is None and c.attempts and c.attempts[-1]["state"] not in _FINAL:
            try:
                client.set_flow_run_state(
                    UUID(c.attempts[-1]["flow_run_id"]),
                    Cancelled(message="the nightly gave up waiting for it"),
                    force=True,
                )
            except Exception:  # best effort: the nightly's own error is the one to report
                pass


def _wait(
    client: SyncPrefectClient,
    children: dict[str, _Child],
    config: NightlyConfig,
    submit: Any,
    logger: Any,
) -> None:
    """Poll the children until each has a final outcome (see `dispatch`)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    start = time.monotonic()
    no_worker_since: float | None = None
    last_note = -1e9
    while True:
        now = time.monotonic()
        for child in children.values():
            if child.final is None and child.retry_at is not None and now >= child.retry_at:
                submit(child)
        waiting = {
            UUID(c.attempts[-1]["flow_run_id"]): c
            for c in children.values()
            if c.final is None and c.attempts and c.retry_at is None
        }
        if not waiting and all(c.final is not None for c in children.values()):
            break
        try:
            runs = (
                client.read_flow_runs(
                    flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=list(waiting)))
                )
                if waiting
                else []
            )
        except Exception as exc:  # a loaded server: ask again next round, the runs go on
            _say(
                f"could not read the children's states ({' '.join(str(exc).split())[:200]})", logger
            )
            runs = []
        queued = False
        for run in runs:
            child = waiting[run.id]
            state = run.state
            kind = state.type.value if state is not None else "SCHEDULED"
            child.attempts[-1]["state"] = kind
            if kind in {"SCHEDULED", "PENDING"}:
                queued = True
            if kind not in _FINAL:
                continue
            msg = " ".join(str(state.message or "").split()) if state is not None else ""
            child.attempts[-1]["message"] = msg
            tries = len(child.attempts)
            if kind == "CRASHED" and tries <= config.retries:
                delay = config.retry_delay_s[min(tries - 1, len(config.retry_delay_s) - 1)]
                _say(
                    f"{child.parent_run}: attempt {tries} crashed ({msg or 'no message'});"
                    f" attempt {tries + 1} in {delay:g} s",
                    logger,
                )
                child.retry_at = time.monotonic() + delay
            else:
                child.final = {"state": kind, "message": msg}
        now = time.monotonic()
        if queued:
            try:
                note = _worker_note(client, str(config.pool))
            except Exception:  # a loaded server: no verdict this round
                note = None
            if note is None:
                no_worker_since = None
            else:
                no_worker_since = no_worker_since if no_worker_since is not None else now
                waited = now - no_worker_since
                if waited >= config.worker_wait_s:
                    raise InputError(f"{note}; gave up after {waited:.0f} s (worker_wait_s)")
                if now - last_note >= config.note_every_s:
                    _say(f"{note} (waiting {waited:.0f} of {config.worker_wait_s:g} s)", logger)
                    last_note = now
        if now - start > config.timeout_s:
            raise InputError(f"nightly runs not finished after {config.timeout_s:g} s (timeout_s)")
        time.sleep(POLL_S)


def dispatch(
    config: NightlyConfig, store_root: str, nightly_id: str, stamp: str, parents: list[str]
) -> dict[str, dict[str, Any]]:
    """Run one child flow run per parent run on the pool; per parent, its attempts and the
    outcome of the last (`{"attempts": [...], "state": ..., "message": ...}`)."""
    from prefect.deployments import run_deployment
    from prefect.logging import get_run_logger

    logger = get_run_logger()
    children = {p: _Child(p, retry_at=0.0) for p in parents}
    settings = config.model_dump(mode="json")

    def submit(child: _Child) -> None:
        try:
            start_attempt(child)
        except Exception as exc:  # the server refused for now (a loaded SQLite: 503)
            child.submit_errors += 1
            msg = " ".join(str(exc).split())[:200]
            if child.submit_errors > SUBMIT_TRIES:
                child.final = {"state": "FAILED", "message": f"could not be started: {msg}"}
                return
            delay = 5.0 * 2 ** (child.submit_errors - 1)
            _say(f"{child.parent_run}: not started ({msg}); trying again in {delay:g} s", logger)
            child.retry_at = time.monotonic() + delay

    def start_attempt(child: _Child) -> None:
        n = len(child.attempts) + 1
        run = cast(
            FlowRun,
            run_deployment(
                name=CHILD_DEPLOYMENT,
                parameters={
                    "store_root": store_root,
                    "nightly_id": nightly_id,
                    "stamp": stamp,
                    "parent_run": child.parent_run,
                    "settings": settings,
                },
                timeout=0,  # return at once; this loop waits for all of them
                flow_run_name=f"{child.parent_run}-attempt{n}",
                idempotency_key=f"{nightly_id}/{child.parent_run}/{n}",
                tags=["ivmp-nightly"],
            ),
        )
        child.attempts.append({"flow_run_id": str(run.id), "state": "SCHEDULED"})
        child.retry_at = None

    with get_client(sync_client=True) as client:
        try:
            _wait(client, children, config, submit, logger)
        except BaseException:  # given up (or interrupted): no child may run for a dead night
            _cancel(client, children)
            raise
    return {p: {"attempts": c.attempts, **(c.final or {})} for p, c in children.items()}
