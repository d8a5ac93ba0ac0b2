"""The sweep flow: reuse a run's point stages, map DE-PSO settings over a task runner, store results."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any

from prefect import flow
from prefect.task_runners import ThreadPoolTaskRunner

from flows.pipeline_flow import new_run_record
from flows.pipelines import pipeline_steps
from flows.run_config import config_model
from flows.server import flow_run_link
from tasks import prefect_tasks
from tasks.progress import Progress
from tasks.stage import StageResult, key_for
from tasks.stages import sweep as sweep_stage
from tasks.storage import stage_outputs
from tasks.storage.store import Store, StoreError


@flow(name="ivmp-sweep", validate_parameters=False)
def _sweep_flow(
    store_root: str, run_id: str, record: dict[str, Any], quiet: bool
) -> dict[str, Any]:
    store = Store(store_root)
    record["prefect_flow_run"] = flow_run_link()
    if not quiet:
        print(f"Prefect flow run {run_id}: {record['prefect_flow_run']['url']}", file=sys.stderr)
    steps = pipeline_steps(record["pipeline"])
    sweep_step = steps[-1]
    parent = store.read_run(record["parent_run"])
    refs = {}
    for step in steps[:-1]:
        ref = store.ref_from_run(parent, step.name)
        if store.lookup(ref.stage, ref.key) is None:
            raise StoreError(f"stage {step.name} of run {parent['run_id']} is missing or damaged")
        refs[step.name] = ref
        record["stages"][step.name] = {
            "key": ref.key,
            "dir": ref.dir,
            "cached": True,
            "seconds": 0.0,
        }
    inputs = {name: refs[name] for name in sweep_step.inputs}
    params = sweep_step.params(
        config_model(record["pipeline"]).model_validate(record["config"]), record["source"]
    )
    assert isinstance(params, sweep_stage.SweepParams)
    key = key_for(sweep_stage.SPEC, params, inputs)
    if (stored := store.lookup("sweep", key)) is not None:
        result = StageResult(stored, cached=True, seconds=0.0)
    else:
        points = stage_outputs.points_input(inputs)
        futures = prefect_tasks.setting_task.map(
            store_root, points, list(range(len(params.settings))), list(params.settings)
        )
        rows = []
        progress = Progress("sweep", len(futures), unit="setting")
        for i, fut in enumerate(futures, 1):
            rows.append(fut.result())
            if not quiet:
                progress.update(i)
        progress.close()
        result = prefect_tasks.sweep_task(store_root, params, inputs, rows=rows)
    record["stages"]["sweep"] = {
        "key": result.ref.key,
        "dir": result.ref.dir,
        "cached": result.cached,
        "seconds": round(result.seconds, 4),
    }
    record["status"] = "complete"
    store.write_run(run_id, record)
    return record


# A temporary local cluster listens on 127.0.0.1 only and serves no dashboard (its default
# is every interface, port 8787).
LOCAL_CLUSTER_KWARGS: dict[str, Any] = {
    "host": "127.0.0.1",
    "dashboard_address": None,
    "n_workers": 2,
    "threads_per_worker": 1,
}


def dask_task_runner(address: str | None) -> Any:
    """DaskTaskRunner on the scheduler at `address`, or on a temporary loopback-only cluster.

    Call after `use_server`: the runner's workers inherit the API URL from the environment.
    """
    import dask
    from prefect_dask import DaskTaskRunner

    # A scheduler that stops answering fails the sweep in seconds, not after dask's 30 s.
    dask.config.set({"distributed.comm.timeouts.connect": "5s"})
    if address:
        return DaskTaskRunner(address=address)
    return DaskTaskRunner(cluster_kwargs=dict(LOCAL_CLUSTER_KWARGS))


def run_sweep(
    store: Store,
    parent: Mapping[str, Any],
    settings: list[dict[str, Any]],
    *,
    runner: str = "threads",
    address: str | None = None,
    quiet: bool = False,
) -> dict[str, Any]:
    if str(parent.get("pipeline", "")).endswith(":sweep"):
        raise StoreError(f"run {parent['run_id']} is itself a sweep; sweep its parent run")
    run_id = store.new_run_id()
    config = config_model(parent["pipeline"]).model_validate(parent["config"])
    source = {**parent.get("source", {}), "sweep_settings": settings}
    record = new_run_record(
        run_id,
        f"{parent['pipeline']}:sweep",
        config,
        source,
        parent=parent["run_id"],
        from_stage="sweep",
    )
    store.write_run(run_id, record)
    if runner == "dask":
        task_runner: Any = dask_task_runner(address)
    else:
        task_runner = ThreadPoolTaskRunner(max_workers=2)
    try:
        return _sweep_flow.with_options(task_runner=task_runner)(
            str(store.root), run_id, record, quiet
        )
    except BaseException as exc:
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        store.write_run(run_id, record)
        raise
