"""Starting a pipeline run against the managed Prefect server: a point file's, a simulated
inspection's, and the flow on the task runner `--runner/--address` names."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from flows.demo_config import demo_config


def flow_with_runner(runner: str = "threads", address: str | None = None) -> Any:
    """`run_flow` on the task runner of `--runner/--address` (per-image work: extract, calibrate)."""
    from flows.pipeline_flow import run_flow
    from flows.task_runners import make_task_runner

    return run_flow.with_options(task_runner=make_task_runner(runner, address))


def run_points_pipeline(
    path: Path, config: Any, quiet: bool = False, refresh: bool = False
) -> dict[str, Any]:
    from tasks.sources.point_files import read_points_file

    read_points_file(path)  # fail on bad input before anything is started or stored
    from flows.server import use_server

    use_server(progress=not quiet)
    from flows.pipeline_flow import run_flow
    from tasks.stages.points import source_params
    from tasks.storage.store import Store

    store = Store()
    run_id = store.new_run_id()
    source = {"points": source_params(path).model_dump(), "points_path": str(path.resolve())}
    from flows.pipelines import stage_names

    redo = tuple(stage_names("points")) if refresh else ()
    return run_flow(str(store.root), run_id, "points", config, source, refresh=redo, quiet=quiet)


def run_demo(args: argparse.Namespace) -> dict[str, Any]:
    """One simulated inspection as `ivmp demo` runs it; returns its run record."""
    from flows.task_runners import check_runner

    check_runner(args.runner, args.address)  # bad input fails before a server is started
    from flows.memory_limit import check_demo_memory

    check_demo_memory(args)  # a scene too large for the memory: one line, before anything
    from flows.server import use_server_soon

    # The server starts while the config is built and the pipeline imported (~5 s of a
    # demo's ~10 s server start); a config error leaves it running for the next command.
    server = use_server_soon(progress=not args.json)
    config = demo_config(args)
    from flows.pipelines import stage_names
    from tasks.storage.store import Store

    store = Store()
    run_id = store.new_run_id()
    pipeline = (
        "observations" if getattr(args, "simulate", "images") == "observations" else "inspection"
    )
    redo = tuple(stage_names(pipeline)) if args.refresh else ()
    flow = flow_with_runner(args.runner, args.address)
    from tasks.parallel import compute_pool

    compute_pool.warm_up()  # the workers import while the server finishes its start
    server.wait()
    record = flow(
        str(store.root),
        run_id,
        pipeline,
        config,
        {"quiet": bool(args.json), "simulation": getattr(args, "simulate", "images")},
        refresh=redo,
        quiet=args.json,
    )
    return record
