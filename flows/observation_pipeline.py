"""The observation-level inspection pipeline (`ivmp demo --simulate observations`): plan ->
acquire (projected centres, no devices, no images) -> calibrate (projected plate dots) ->
reconstruct -> adjust -> flatness -> report. No rendering and no extraction: the acquire stage
writes the observations the extract stage would (`tasks.stages.observe`).
"""

from __future__ import annotations

from typing import Any

from flows.inspection_pipeline import _PLAN, _adjust_params
from flows.step import Step
from tasks import prefect_tasks
from tasks.stages import adjust, observe, reconstruct
from tasks.stages import flatness as flatness_stage
from tasks.stages import report as report_stage


def _acquire_params(cfg: Any, src: Any) -> observe.ObservationAcquireParams:
    from ivmp_core.geometry.camera_model import PROFILES

    binning = PROFILES[cfg.camera_profile].binning
    return observe.ObservationAcquireParams(
        noise_px=observe.EXTRACTION_NOISE_PX * binning, seed=cfg.acquire.seed
    )


def _calibrate_params(cfg: Any, src: Any) -> observe.ObservationCalibrateParams:
    assert cfg.rig is not None, "the config is resolved before a run starts"
    views = cfg.calibrate.views.model_copy(update={"seed": cfg.acquire.seed})
    return observe.ObservationCalibrateParams(
        cameras=cfg.rig,
        plate=cfg.calibrate.plate,
        views=views,
        calibration=cfg.calibrate.calibration,
        seed=cfg.acquire.seed,
    )


_OBSERVED = ("acquire", "calibrate")

OBSERVATION_PIPELINE: tuple[Step, ...] = (
    _PLAN,
    Step(observe.ACQUIRE_SPEC, prefect_tasks.observe_task, _acquire_params, inputs=("plan",)),
    Step(observe.CALIBRATE_SPEC, prefect_tasks.observe_calibrate_task, _calibrate_params),
    Step(
        reconstruct.SPEC,
        prefect_tasks.reconstruct_task,
        lambda cfg, src: cfg.reconstruct,
        inputs=_OBSERVED,
    ),
    Step(
        adjust.SPEC, prefect_tasks.adjust_task, _adjust_params, inputs=(*_OBSERVED, "reconstruct")
    ),
    Step(
        flatness_stage.SPEC,
        prefect_tasks.flatness_task,
        lambda cfg, src: cfg.flatness.params(),
        inputs=("adjust",),
    ),
    Step(
        report_stage.SPEC,
        prefect_tasks.report_task,
        lambda cfg, src: report_stage.stage_params(cfg, dict(src)),
        inputs=("acquire", "calibrate", "reconstruct", "adjust", "flatness"),
    ),
)
