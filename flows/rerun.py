"""A rerun: a new run of a stored run that reuses every stage upstream of one
(`ivmp rerun RUN --from STAGE`, contract 4, and the nightly reprocessing)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flows.config import load_model
from flows.run_summary import stage_summary

# `--set` keys that name a run's source rather than a stage parameter: a new point file is a new
# `points` key (its content hash is taken now), never new content under the old one.
SOURCE_SETS = {"points.path": "points"}


def _rerun_source(parent: dict[str, Any], sets: list[str]) -> tuple[dict[str, Any], list[str]]:
    """(the rerun's source, the remaining --set items) with source overrides applied."""
    from flows.config import ConfigError, parse_value

    source = dict(parent.get("source") or {})
    rest = []
    for item in sets:
        key, _, raw = item.partition("=")
        pipeline = SOURCE_SETS.get(key.strip())
        if pipeline is None:
            rest.append(item)
            continue
        if str(parent.get("pipeline", "")).partition(":")[0] != pipeline:
            raise ConfigError(f"--set {key.strip()}: only for a {pipeline} run")
        from tasks.sources.point_files import read_points_file, source_params

        path = Path(str(parse_value(raw.strip()))).resolve()
        read_points_file(path)  # a bad file fails before anything is started or stored
        source["points"] = source_params(path).model_dump()
        source["points_path"] = str(path)
    return source, rest


def rerun_config(parent_id: str, sets: list[str]) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """The stored run `parent_id`, its config and its source with `sets` applied (no Prefect,
    no server)."""
    from flows.run_config import config_model
    from tasks.storage.store import Store, validate_run_id

    validate_run_id(parent_id)
    parent = Store().read_run(parent_id)
    source, config_sets = _rerun_source(parent, sets)
    model = config_model(str(parent.get("pipeline")))
    base = parent.get("config")
    return parent, load_model(model, None, config_sets, base=base or {}), source


def rerun_run(
    parent_id: str,
    from_stage: str,
    sets: list[str],
    quiet: bool = False,
    flow: Any = None,
    run_id: str | None = None,
) -> dict[str, Any]:
    """A new run of stored run `parent_id` reusing every stage upstream of `from_stage`.

    What `ivmp rerun` and the nightly flow both do. The caller has called `use_server` first.
    Returns the run id, its directory, the parent, its stages and (if computed) the flatness
    summary. `flow`: `run_flow` with a task runner (`--runner`), default the thread pool.
    `run_id`: the new run's id (the nightly derives it, so a retry rewrites the same run).
    """
    from tasks.storage.store import Store

    store = Store()
    parent, config, source = rerun_config(parent_id, sets)
    from flows.pipeline_flow import check_outside, new_run_record, plan_rerun, run_flow

    # Refused before anything is recorded: a damaged reused stage, or an outside input (a
    # point file, replayed images) whose content is no longer what the keys record.
    reuse, _ = plan_rerun(store, parent, from_stage, config, source)
    check_outside(parent["pipeline"], config, source, skip=tuple(reuse))
    run_id = run_id or store.new_run_id()
    record = new_run_record(
        run_id, parent["pipeline"], config, source, parent=parent_id, from_stage=from_stage
    )
    record["overrides"] = list(sets)
    record = (flow or run_flow)(
        str(store.root),
        run_id,
        parent["pipeline"],
        config,
        source,
        reuse=reuse,  # the rest is computed, or reused when its key is already stored intact
        record=record,
        quiet=quiet,
    )
    out = {
        "run_id": run_id,
        "run_dir": str(store.run_dir(run_id)),
        "parent_run": parent_id,
        "stages": record["stages"],
    }
    if "flatness" in record["stages"]:
        out.update({k: v for k, v in stage_summary(record, "flatness").items() if k not in out})
    return out
