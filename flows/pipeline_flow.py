"""The Prefect flow that runs a pipeline (`flows.pipelines`) into a run directory.

`run_flow` runs the steps in order against the store
(a step that needs nothing still to come starts early, `run_concurrently`); a step whose
reference is handed in (`reuse`, from a parent run) is not executed but recorded as
cached. run.json is rewritten after every stage, so an interrupted run shows how far it got.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, wait
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow

from flows.pipelines import pipeline_steps, stage_names
from flows.run_config import config_model
from flows.server import flow_run_link
from flows.server_watch import ServerWatch
from flows.step import Step
from ivmp_core.params import Params
from tasks.stage import StageResult, check_outside_inputs
from tasks.storage.store import StageRef, Store, StoreError, code_version


def new_run_record(
    run_id: str,
    pipeline: str,
    config: Params,
    source: Mapping[str, Any],
    parent: str | None = None,
    from_stage: str | None = None,
) -> dict[str, Any]:
    return {
        "run_id": run_id,
        "created_utc": datetime.now(UTC).isoformat(),
        "pipeline": pipeline,
        "status": "running",
        "parent_run": parent,
        "from_stage": from_stage,
        "command": sys.argv,
        # Who runs it: a "running" record whose process is gone was interrupted (`ivmp runs`).
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "software": code_version(),
        "config": config.model_dump(mode="json"),
        "source": dict(source),
        "stages": {},
    }


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@flow(name="ivmp-run", log_prints=False, validate_parameters=False)
def run_flow(
    store_root: str,
    run_id: str,
    pipeline: str,
    config: Params,
    source: dict[str, Any],
    reuse: dict[str, StageRef] | None = None,
    refresh: tuple[str, ...] = (),
    record: dict[str, Any] | None = None,
    quiet: bool = False,
) -> dict[str, Any]:
    """Run `pipeline` into run directory `run_id`; returns the final run record."""
    store = Store(store_root)
    reuse = reuse or {}
    record = record or new_run_record(run_id, pipeline, config, source)
    record["prefect_flow_run"] = flow_run_link()
    store.write_run(run_id, record)
    if not quiet:
        _progress(f"Prefect flow run {run_id}: {record['prefect_flow_run']['url']}")
    steps = pipeline_steps(pipeline)
    lock = threading.Lock()

    def run_step(step: Step, inputs: dict[str, StageRef]) -> StageRef:
        t0 = time.perf_counter()
        if step.name in reuse:
            ref = reuse[step.name]
            if store.lookup(ref.stage, ref.key) is None:
                raise StoreError(
                    f"stage {step.name} ({ref.key}) of run {record.get('parent_run')} is missing or"
                    " damaged; run `ivmp audit` on it"
                )
            result = StageResult(ref, cached=True, seconds=time.perf_counter() - t0)
        else:
            # The run id reaches the parameters (the report names its run), not run.json.
            params = step.params(config, {**source, "run_id": run_id})
            state = step.task(
                store_root,
                params,
                inputs,
                refresh=step.name in refresh,
                return_state=True,
                **step.runtime(source),
            )
            result = state.result()
            if state.name == "Cached":
                result = StageResult(result.ref, cached=True, seconds=time.perf_counter() - t0)
        with lock:
            record["stages"][step.name] = {
                "key": result.ref.key,
                "dir": result.ref.dir,
                "cached": result.cached,
                "seconds": round(result.seconds, 4),
            }
            # In pipeline order, whichever of two concurrent stages finished first.
            record["stages"] = {
                s.name: record["stages"][s.name] for s in steps if s.name in record["stages"]
            }
            store.write_run(run_id, record)
        if not quiet:
            tag = "cached" if result.cached else f"{result.seconds:.2f} s"
            i = steps.index(step) + 1
            _progress(f"[{i}/{len(steps)}] {step.name:<12} {result.ref.key}  {tag}")
        return result.ref

    def server_lost() -> str:
        return record_server_lost(store, run_id, record, steps, lock)

    api_url = os.environ.get("PREFECT_API_URL")
    watch = ServerWatch(api_url, server_lost) if api_url else contextlib.nullcontext()
    try:
        with watch:
            run_concurrently(steps, run_step)
    except BaseException as exc:
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(StoreError):  # a full disk: the stage's own error says it
            store.write_run(run_id, record)
        raise
    record["status"] = "complete"
    record["finished_utc"] = datetime.now(UTC).isoformat()
    store.write_run(run_id, record)
    return record


def record_server_lost(
    store: Store,
    run_id: str,
    record: dict[str, Any],
    steps: tuple[Step, ...],
    lock: threading.Lock,
) -> str:
    """Record the run as interrupted by the loss of its Prefect server; the line to print."""
    held = lock.acquire(timeout=5)  # a stage may be writing run.json this moment
    try:
        record["status"] = "interrupted"
        record["error"] = "the Prefect server stopped during the run"
        store.write_run(run_id, record)
    finally:
        if held:
            lock.release()
    todo = [s.name for s in steps if s.name not in record["stages"]]
    line = (
        f"the Prefect server at {os.environ.get('PREFECT_API_URL')} stopped during run "
        f"{run_id}; its {len(record['stages'])} finished stages are kept"
    )
    if todo:
        line += f"; to finish it: `ivmp server start`, then `ivmp rerun {run_id} --from {todo[0]}`"
    return line


def run_concurrently(
    steps: tuple[Step, ...], run_step: Callable[[Step, dict[str, StageRef]], StageRef]
) -> dict[str, StageRef]:
    """Run every step once its inputs are made; returns each step's stage ref.

    The first ready step in pipeline order runs here; the other steps ready at that moment
    (the calibration, which reads nothing, beside the plan and the acquisition) start in
    threads of this flow run (Prefect's context copied into them, so their task runs are the
    flow's), their CPU work on the task runner / compute pool like the rest. With nothing
    ready, this waits for an early step. Ctrl-C stops the run at once (the early threads are
    daemons). A failed early step stops the run before the next step starts; a failure here
    waits for the early steps, whose stored stages stay reusable, then raises.
    """
    refs: dict[str, StageRef] = {}
    early: dict[str, Future[StageRef]] = {}
    waiting = list(steps)

    def collect_early() -> None:
        for name, future in list(early.items()):
            if future.done():
                del early[name]
                refs[name] = future.result()  # raises the early step's error

    try:
        while waiting or early:
            collect_early()
            ready = [s for s in waiting if all(n in refs for n in s.inputs)]
            if not ready:
                if not early:  # a step whose input no step makes: a declaration error
                    names = ", ".join(s.name for s in waiting)
                    raise StoreError(f"pipeline steps never ready: {names}")
                wait(list(early.values()), return_when=FIRST_COMPLETED)
                continue
            step, *others = ready
            for s in ready:
                waiting.remove(s)
            for later in others:
                early[later.name] = _start_thread(
                    run_step, later, {n: refs[n] for n in later.inputs}
                )
            refs[step.name] = run_step(step, {n: refs[n] for n in step.inputs})
    except Exception:
        wait(list(early.values()))
        raise
    return refs


def _start_thread(fn: Callable[..., StageRef], *args: Any) -> Future[StageRef]:
    future: Future[StageRef] = Future()
    context = contextvars.copy_context()

    def target() -> None:
        try:
            future.set_result(context.run(fn, *args))
        except BaseException as exc:
            future.set_exception(exc)

    threading.Thread(target=target, name="early-stage", daemon=True).start()
    return future


def check_outside(
    pipeline: str, config: Params, source: Mapping[str, Any], skip: tuple[str, ...] = ()
) -> None:
    """Before a run starts: every outside input of the stages it will compute (all but `skip`)
    still has the content its key records; else InputError naming the file and both hashes."""
    for step in pipeline_steps(pipeline):
        if step.name not in skip:
            check_outside_inputs(step.spec, step.params(config, source), step.runtime(source))


def plan_rerun(
    store: Store,
    parent: Mapping[str, Any],
    from_stage: str,
    config: Params,
    source: Mapping[str, Any] | None = None,
) -> tuple[dict[str, StageRef], tuple[str, ...]]:
    """Which stages a rerun reuses (upstream of `from_stage`) and which it computes.

    `source`: the rerun's source (default: the parent's; `--set points.path=...` changes it).
    Raises StoreError, before anything is recorded, when a reused stage is missing or damaged
    or when the overrides change a stage upstream of `from_stage`.
    """
    pipeline = parent["pipeline"]
    names = stage_names(pipeline)
    if from_stage not in names:
        raise StoreError(
            f"unknown stage {from_stage!r} for a {pipeline} run (stages: {', '.join(names)})"
        )
    cut = names.index(from_stage)
    upstream = names[:cut]
    old_config = config_model(pipeline).model_validate(parent["config"])
    steps = {s.name: s for s in pipeline_steps(pipeline)}
    old_source = parent.get("source", {})
    source = old_source if source is None else source
    for name in upstream:
        # Overriding an upstream stage's parameters would make the reused stage a lie.
        try:
            old_params = steps[name].params(old_config, old_source)
            new_params = steps[name].params(config, source)
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(
                f"run {parent.get('run_id')}: stage {name}'s parameters cannot be derived from "
                f"its run record ({type(exc).__name__}: {exc})"
            ) from None
        if old_params != new_params:
            raise StoreError(
                f"--set changes stage {name}, which is upstream of --from {from_stage}"
            )
    reuse = {name: store.ref_from_run(parent, name) for name in upstream}
    for name, ref in reuse.items():
        if (problems := store.verify_stage_dir(Path(ref.dir), key=ref.key)) != []:
            raise StoreError(
                f"stage {name} ({ref.key}) of run {parent.get('run_id')} is damaged or missing "
                f"({problems[0]}); run `ivmp audit {parent.get('run_id')}`"
            )
    return reuse, tuple(names[cut:])
