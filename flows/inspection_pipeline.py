"""The inspection pipeline, one line per stage (imported on demand: it pulls in devices, OpenCV,
pycolmap): plan -> acquire -> calibrate -> extract -> reconstruct -> adjust -> flatness -> report.
"""

from __future__ import annotations

from typing import Any

from flows.step import Step
from tasks import prefect_tasks
from tasks.stages import acquire, adjust, calibrate, extract, plan, reconstruct
from tasks.stages import flatness as flatness_stage
from tasks.stages import report as report_stage


def _calibrate_params(cfg: Any, src: Any) -> calibrate.CalibrateStageParams:
    assert cfg.rig is not None, "the config is resolved before a run starts"
    return calibrate.stage_params(
        cfg.calibrate,
        cfg.rig,
        cfg.acquire.render,
        cfg.acquire.seed,
        cfg.simulated,
        replay=cfg.acquire.replay,
    )


def _adjust_params(cfg: Any, src: Any) -> adjust.AdjustStageParams:
    params = cfg.adjust.params()
    if cfg.calibrate.mode == "self":  # no calibration: the adjustment calibrates the rig
        params = params.model_copy(
            update={
                "refine_sensor_from_rig": True,
                "refine_focal_length": True,
                "refine_principal_point": True,
                "refine_distortion": True,
                "propagate_calibration": False,
            }
        )
    return adjust.AdjustStageParams(
        adjust=params, scale_bars=cfg.scale_bars(), surface=cfg.flatness.selection()
    )


PHOTOGRAMMETRY = ("acquire", "calibrate", "extract")

_PLAN = Step(
    plan.SPEC,
    prefect_tasks.plan_task,
    lambda cfg, src: plan.PlanStageParams(
        scene=cfg.scene,
        rig=cfg.rig,
        plan=cfg.plan,
        kinematics=plan.kinematics_from(cfg.acquire.devices),
        plate=cfg.calibrate.plate,
        views=cfg.calibrate.views,
    ),
)
_ACQUIRE = Step(
    acquire.SPEC,
    prefect_tasks.acquire_task,
    lambda cfg, src: cfg.acquire,
    inputs=("plan",),
    runtime=lambda src: {"quiet": bool(src.get("quiet", False))},
)
_DOWNSTREAM: tuple[Step, ...] = (
    Step(calibrate.SPEC, prefect_tasks.calibrate_task, _calibrate_params),
    Step(
        extract.SPEC, prefect_tasks.extract_task, lambda cfg, src: cfg.extract, inputs=("acquire",)
    ),
    Step(
        reconstruct.SPEC,
        prefect_tasks.reconstruct_task,
        lambda cfg, src: cfg.reconstruct,
        inputs=PHOTOGRAMMETRY,
    ),
    Step(
        adjust.SPEC,
        prefect_tasks.adjust_task,
        _adjust_params,
        inputs=(*PHOTOGRAMMETRY, "reconstruct"),
    ),
    Step(
        flatness_stage.SPEC,
        prefect_tasks.flatness_task,
        lambda cfg, src: cfg.flatness.params(),
        inputs=("adjust",),
    ),
)


def _report(inputs: tuple[str, ...]) -> Step:
    return Step(
        report_stage.SPEC,
        prefect_tasks.report_task,
        lambda cfg, src: report_stage.stage_params(cfg, dict(src)),
        inputs=inputs,
    )


_REPORT_INPUTS = ("acquire", "calibrate", "extract", "reconstruct", "adjust", "flatness")

# The inspection's report also shows the plan's prediction beside the result (network design).
INSPECTION_PIPELINE: tuple[Step, ...] = (
    _PLAN,
    _ACQUIRE,
    *_DOWNSTREAM,
    _report(("plan", *_REPORT_INPUTS)),
)

# Reprocessing stored images: the acquisition replays them (no plan, no devices); the rig comes
# from `calibrate.rig_file`.
REPLAY_PIPELINE: tuple[Step, ...] = (
    Step(acquire.SPEC, prefect_tasks.acquire_task, lambda cfg, src: cfg.acquire),
    *_DOWNSTREAM,
    _report(_REPORT_INPUTS),
)
