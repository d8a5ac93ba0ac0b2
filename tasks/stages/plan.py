"""Stage `plan`: stations in route order, predicted coverage, precision and campaign time.

Reads: the scene, rig, plan parameters, the platform's kinematics (from the device configs) and
the calibration campaign (no upstream stage). Writes: `stations.parquet` (with `reason`: why the
station is in the plan), `plan_images.parquet`, `coverage.parquet`, `predicted_points.parquet`
(per-target predicted sigmas and the weakest mode, `network_design`) and `plan.json` (route
lengths, `predicted_flatness_u_mm`, `predicted_campaign_s` with its breakdown, the weakest
mode, where sigma is worst, the plate views, the prediction's seconds).
An impossible geometry, or a plan that cannot see every target, is rejected with one line
before anything is stored. A design to a target is made before the run (`design_config`), so
that the calibration campaign uses the designed plate views too.
"""

from __future__ import annotations

import sys
from typing import Any

from devices.config import DevicesConfig
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.params import Params
from ivmp_core.planning.campaign_time import CampaignKinematics, campaign_time
from ivmp_core.planning.design_search import Design, design_plan, poses_of, replay_design
from ivmp_core.planning.network_design import Prediction, PredictionParams, predict
from ivmp_core.planning.path_plan import Plan, PlanParams
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.scene import SceneParams, build_scene
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.schemas import COVERAGE, PLAN_IMAGES, PREDICTED_POINTS, STATIONS
from tasks.storage.store import StageRef, StageWriter, Store

# 4: the prediction fitted to rendered runs (sigma, plate, MC bias).
# 5: the prediction follows calibrate.mode (self-calibration: no plate prior, no plate views)
# 6: the predicted u's bias term follows flatness v7's U_BIAS_FRACTION (0.617, was 0.325).
# 7: the design ranks its moves by the Monte Carlo's u (was a trace score); designs change.
SPEC = StageSpec("plan", 8)


SELF_NOTE = (
    "the prediction assumes self-calibration (no plate campaign): the self-calibrating "
    "adjustment's own covariance, whose sigmas were 0.66-0.68x the errors in y and z on "
    "rendered quick demos (bench/self_calibration.py --seeds 301-305): not validated"
)


def kinematics_from(devices: DevicesConfig) -> CampaignKinematics:
    """The platform's kinematics as the device configs state them (commanded speeds from
    `platform.toml`, accelerations, settle times, homes and the trigger's readout from
    `simulator.toml`, the physics the simulators run: a real platform's are its data sheet's)."""
    spd = {n: d.speeds for n, d in devices.platform.devices.items()}
    sim = devices.simulator.devices
    axes = [a for a in ("pan", "tilt", "roll") if a in sim]
    return CampaignKinematics(
        agv_speed_mm_s=spd.get("agv", {}).get("linear_mm_s", 500.0),
        agv_accel_mm_s2=sim["agv"].accel.get("linear_mm_s", 300.0),
        agv_settle_s=sim["agv"].settle_s,
        agv_turn_speed_deg_s=spd.get("agv", {}).get("angular_deg_s", 10.0),
        agv_turn_accel_deg_s2=sim["agv"].accel.get("angular_deg_s", 20.0),
        lift_speed_mm_s=spd.get("lift", {}).get("speed_mm_s", 100.0),
        lift_accel_mm_s2=sim["lift"].accel.get("speed_mm_s", 200.0),
        lift_settle_s=sim["lift"].settle_s,
        axis_speed_deg_s=min(spd.get(a, {}).get("speed_deg_s", 30.0) for a in axes),
        axis_accel_deg_s2=min(sim[a].accel.get("speed_deg_s", 60.0) for a in axes),
        axis_settle_s=max(sim[a].settle_s for a in axes),
        readout_s=devices.simulator.trigger.readout_s,
        home_agv_xy_mm=(sim["agv"].home.get("x_mm", 0.0), sim["agv"].home.get("y_mm", 0.0)),
        home_lift_mm=sim["lift"].home.get("height_mm", 450.0),
    )


class PlanStageParams(Params):
    """Everything the plan depends on: the scene it is made for, the rig, the planner, the
    platform's kinematics, the calibration campaign and the prediction's settings."""

    scene: SceneParams
    rig: Rig
    plan: PlanParams
    kinematics: CampaignKinematics = CampaignKinematics()
    plate: PlateParams = PlateParams()
    views: ViewParams = ViewParams()
    predict: PredictionParams = PredictionParams()


def check_plate_views(views: ViewParams) -> None:
    if views.n_views < 3:
        raise InputError(
            f"a plate-view budget of {views.n_views} cannot calibrate the rig: the campaign needs "
            f"at least 3 views (the default campaign uses {ViewParams().n_views})"
        )


def one_blas_thread() -> Any:
    """A context with BLAS on one thread (process-wide, so only where nothing else runs: the
    design, made before a run starts, and `ivmp plan`). The prediction is many dense solves of
    a few hundred unknowns (eigh, inv); OpenBLAS's threads gain nothing at that size on 2 cores
    and, when the machine is busy, spin: an eigh of the 0.002 mm design's covariance took 70x
    the CPU of one thread (bench/design_speed.py). Results differ by float round-off only."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def plate_views_of(params: PlanStageParams) -> int:
    """The plate views the campaign takes: none when the rig calibrates itself."""
    return 0 if params.predict.calibration_mode == "self" else int(params.views.n_views)


def design_config(params: PlanStageParams) -> Design:
    """The design to ``params.plan.target_flatness_u_mm`` (see `design_search`)."""
    if plate_views_of(params):
        check_plate_views(params.views)
    with one_blas_thread():
        return design_plan(
            build_scene(params.scene),
            params.rig,
            params.plan,
            params.views,
            params.plate,
            params.kinematics,
            params.predict,
            progress=lambda line: print(line, file=sys.stderr, flush=True),
        )


def plan_and_predict(
    params: PlanStageParams,
) -> tuple[Plan, list[str], Prediction | str | None, Any]:
    """The plan (design moves replayed), why each station is in it, its prediction, its time.

    BLAS threads as the caller has them: inside a run the calibration runs beside this stage
    in the same process, and a process-wide limit would change its round-off (`ivmp plan`,
    which runs nothing else, calls this under `one_blas_thread`)."""
    if plate_views_of(params):
        check_plate_views(params.views)
    scene = build_scene(params.scene)
    plan, views, reasons = replay_design(scene, params.rig, params.plan, params.views)
    pred: Prediction | str | None = None
    if params.predict.enabled:
        try:
            pred = predict(
                scene, params.rig, poses_of(plan.stations), params.predict, params.plate, views
            )
        except InputError as exc:
            if params.plan.target_flatness_u_mm is not None:
                raise
            pred = f"no prediction: {exc}"  # e.g. the quick camera's dots are below 4 px
    views_taken = plate_views_of(params.model_copy(update={"views": views}))
    return plan, reasons, pred, campaign_time(plan.stations, params.kinematics, views_taken)


def summary(plan: Plan, pred: Prediction | str | None, ct: Any, params: PlanStageParams) -> dict:
    """plan.json: contract 15's keys and the rest of the prediction."""
    out: dict[str, Any] = {
        "n_stations": len(plan.stations),
        "n_images": len(plan.images),
        "route_length_mm": plan.route_length_mm,
        "naive_route_length_mm": plan.naive_route_length_mm,
        "min_images_per_target": int(plan.coverage["n_images"].min()),
        "min_best_angle_deg": float(plan.coverage["best_angle_deg"].min()),
        "predicted_campaign_s": ct.total_s,
        # What the simulated clock measures (`campaign_s`): the stations, the plate campaign apart.
        "predicted_acquisition_s": ct.total_s - ct.breakdown["calibrating"],
        "campaign_breakdown_s": ct.breakdown,
        "plate_views": plate_views_of(params),
        # Which calibration the prediction assumes: the plate campaign's, or self-calibration.
        "calibration_mode": params.predict.calibration_mode,
        "design_moves": list(params.plan.design_moves),
    }
    if params.plan.target_flatness_u_mm is not None:
        out["target_flatness_u_mm"] = params.plan.target_flatness_u_mm
    if isinstance(pred, str):
        out["prediction_note"] = pred
    elif pred is not None:
        if params.predict.calibration_mode == "self":
            out["prediction_note"] = SELF_NOTE
        out.update(
            predicted_flatness_u_mm=pred.flatness_u_mm,
            predicted_observations=pred.n_observations,
            predicted_weakest_mode=pred.weakest_mode,
            predicted_worst_sigma=pred.worst,
            predicted_calibration_share=pred.calibration_share,
            prediction_seconds=pred.seconds,
        )
    return out


def _compute(
    writer: StageWriter, params: PlanStageParams, inputs: dict[str, StageRef], store: Store
) -> None:
    plan, reasons, pred, ct = plan_and_predict(params)
    stations = plan.stations.drop(columns=["generation_index"], errors="ignore")
    writer.write_table(STATIONS, stations.assign(reason=reasons))
    writer.write_table(PLAN_IMAGES, plan.images)
    writer.write_table(
        COVERAGE, plan.coverage.assign(target_id=plan.coverage["target_id"].astype(str))
    )
    if isinstance(pred, Prediction):
        writer.write_table(PREDICTED_POINTS, pred.points)
    out = summary(plan, pred, ct, params)
    out.pop("prediction_seconds", None)  # wall-clock: not content
    writer.write_json("plan.json", out)


def run(
    store_root: str, params: PlanStageParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
