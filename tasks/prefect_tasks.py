"""The stages as Prefect tasks, wrapped here once (the stage modules themselves are Prefect-free).

Each stage module of `tasks/stages/` declares its spec, parameters, compute and a plain `run`
function; this module turns every `run` into a Prefect task whose cache key is the stage key
(`StageCachePolicy`), and every per-item `ItemWork` a stage maps (one image, one calibration
view, one sweep setting) into the task it runs as on the flow's task runner. The flows import
the tasks from here. Besides this module only the parallel-work plumbing
(`tasks.parallel.fan_out`, lazily) imports Prefect in `tasks/`; `tests/test_layers.py` holds it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefect import task
from prefect.artifacts import create_link_artifact, create_markdown_artifact, create_table_artifact
from prefect.cache_policies import CachePolicy
from prefect.context import TaskRunContext

from tasks.parallel.fan_out import item_task
from tasks.stage import StageResult, StageSpec, key_for
from tasks.stages import (
    acquire,
    adjust,
    calibrate,
    extract,
    flatness,
    network_adjust,
    network_import,
    observe,
    plan,
    points,
    reconstruct,
    sweep,
)
from tasks.stages import report as report_stage
from tasks.storage.schemas import FLATNESS_SUMMARY
from tasks.storage.store import StageRef, Store


@dataclass
class StageCachePolicy(CachePolicy):
    """Prefect cache policy keyed by the stage key (plus the store root), valid only while intact."""

    spec: StageSpec | None = None

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        assert self.spec is not None
        store = Store(inputs["store_root"])
        key = key_for(self.spec, inputs["params"], inputs.get("inputs") or {})
        if inputs.get("refresh") or store.lookup(self.spec.name, key) is None:
            return None
        root_tag = hashlib.sha256(str(store.root.resolve()).encode()).hexdigest()[:8]
        return f"ivmp-{root_tag}-{self.spec.name}-{key}"


def stage_task_options(spec: StageSpec) -> dict[str, Any]:
    """Keyword arguments for `@task` shared by every stage task."""
    return {
        "name": spec.name,
        "cache_policy": StageCachePolicy(spec=spec),
        "persist_result": True,
        "task_run_name": f"{spec.name}",
    }


def publish_artifacts(store: Store, result: StageResult, flatness: StageRef) -> None:
    """Prefect artifacts of the run: a markdown summary, the flatness table, a link to the page."""
    stage_dir = Path(result.ref.dir)
    report = json.loads((stage_dir / "report.json").read_text())
    path = stage_dir / "report.html"
    create_markdown_artifact(
        key="ivmp-report",
        markdown=report_stage.artifact_markdown(report, path),
        description="IVMP inspection summary",
    )
    flat = store.read_table(flatness, FLATNESS_SUMMARY)
    rows = [
        {str(k): (None if isinstance(v, float) and v != v else v) for k, v in r.items()}
        for r in flat[["scope", "method", "flatness_mm", "gap_to_exact_mm", "n_points"]].to_dict(
            orient="records"
        )
    ]
    create_table_artifact(
        key="ivmp-flatness", table=rows, description="Flatness by scope and method (mm)"
    )
    create_link_artifact(
        key="ivmp-report-link",
        link=path.as_uri(),
        link_text=f"inspection report ({report['verdict']['headline']})",
        # The UI shows no href for a file:// link, so the path is spelled out for copying.
        description=f"Self-contained HTML report, on the store's machine: {path}",
    )


plan_task = task(**stage_task_options(plan.SPEC))(plan.run)
acquire_task = task(**stage_task_options(acquire.SPEC))(acquire.run)
calibrate_task = task(**stage_task_options(calibrate.SPEC))(calibrate.run)
extract_task = task(**stage_task_options(extract.SPEC))(extract.run)
reconstruct_task = task(**stage_task_options(reconstruct.SPEC))(reconstruct.run)
adjust_task = task(**stage_task_options(adjust.SPEC))(adjust.run)
flatness_task = task(**stage_task_options(flatness.SPEC))(flatness.run)
sweep_task = task(**stage_task_options(sweep.SPEC))(sweep.run)
points_task = task(**stage_task_options(points.SPEC))(points.run)
observe_task = task(**stage_task_options(observe.ACQUIRE_SPEC))(observe.run_acquire)
observe_calibrate_task = task(**stage_task_options(observe.CALIBRATE_SPEC))(observe.run_calibrate)
network_import_task = task(**stage_task_options(network_import.SPEC))(network_import.run)
network_orient_task = task(**stage_task_options(network_adjust.ORIENT_SPEC))(
    network_adjust.run_orient
)
network_adjust_task = task(**stage_task_options(network_adjust.ADJUST_SPEC))(
    network_adjust.run_adjust
)


@task(**stage_task_options(report_stage.SPEC))
def report_task(
    store_root: str,
    params: report_stage.ReportStageParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    """The report stage, then its Prefect artifacts (summary, flatness table, link to the page)."""
    result = report_stage.run(store_root, params, inputs, refresh=refresh)
    publish_artifacts(Store(store_root), result, inputs["flatness"])
    return result


# Per-item work, mapped by the stages (`map_items`) or by a flow (the sweep's settings).
extract_image_task = item_task(extract.EXTRACT_IMAGE)
calibration_view_task = item_task(calibrate.PLATE_VIEW)
setting_task = item_task(sweep.SETTING)
