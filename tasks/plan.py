"""Stage `plan`: stations in route order and the predicted coverage (paper §3.1).

Reads: the scene, rig and plan parameters (no upstream stage). Writes: `stations.parquet`,
`plan_images.parquet`, `coverage.parquet`, `plan.json` (route lengths against the naive order).
An impossible geometry is rejected with the planner's one-line reason before anything is stored.
"""

from __future__ import annotations

from prefect import task

from ivmp_core.geometry.camera_model import Rig
from ivmp_core.params import Params
from ivmp_core.planning.path_plan import PlanParams, plan_stations
from ivmp_core.simulation.scene import SceneParams, build_scene
from tasks.schemas import COVERAGE, PLAN_IMAGES, STATIONS
from tasks.stage import StageResult, StageSpec, run_stage, stage_task_options
from tasks.store import StageRef, StageWriter, Store

SPEC = StageSpec("plan", 1)


class PlanStageParams(Params):
    """Everything the plan depends on: the scene it is made for, the rig and the planner."""

    scene: SceneParams
    rig: Rig
    plan: PlanParams


def _compute(
    writer: StageWriter, params: PlanStageParams, inputs: dict[str, StageRef], store: Store
) -> None:
    plan = plan_stations(build_scene(params.scene), params.rig, params.plan)
    stations = plan.stations.drop(columns=["generation_index"], errors="ignore")
    writer.write_table(STATIONS, stations)
    writer.write_table(PLAN_IMAGES, plan.images)
    writer.write_table(
        COVERAGE, plan.coverage.assign(target_id=plan.coverage["target_id"].astype(str))
    )
    writer.write_json(
        "plan.json",
        {
            "n_stations": len(plan.stations),
            "n_images": len(plan.images),
            "route_length_mm": plan.route_length_mm,
            "naive_route_length_mm": plan.naive_route_length_mm,
            "min_images_per_target": int(plan.coverage["n_images"].min()),
            "min_best_angle_deg": float(plan.coverage["best_angle_deg"].min()),
        },
    )


@task(**stage_task_options(SPEC))
def plan_task(
    store_root: str, params: PlanStageParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
