"""Every pipeline, declared once: one line per stage, each naming its stage, its Prefect task,
the function that maps the run's config to its parameters, and its inputs.

`PIPELINES` names every pipeline a run can record; `<base>:sweep` is the base's stages up to
the points, then the DE-PSO sweep (`ivmp sweep`). Each declaration imports its stages when it is
built, not when this module is: a stage module imports Prefect, which must not load before
`use_server` has set its API URL, and the inspection's stages pull in devices, OpenCV and
pycolmap, which `ivmp flatness --store` never needs. How a config section becomes a stage's
parameters is the config's (`flows.inspection_config`, `flows.network_config`), not repeated here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from flows.step import Step


def points_pipeline() -> tuple[Step, ...]:
    """`ivmp flatness POINTS --store`: the point file, its flatness, the report."""
    from tasks import prefect_tasks
    from tasks.stages import points as points_stage

    return (
        Step(
            points_stage.SPEC,
            prefect_tasks.points_task,
            lambda cfg, src: points_stage.PointsSource(**src["points"]),
            runtime=lambda src: {"path": src["points_path"]},
        ),
        _flatness_step(("points",), lambda cfg, src: cfg.flatness),
        _report_step(("points", "flatness")),
    )


def inspection_pipeline() -> tuple[Step, ...]:
    """`ivmp demo`: plan -> acquire -> calibrate -> extract -> reconstruct -> adjust -> flatness
    -> report; the report also shows the plan's prediction beside the result (network design)."""
    from tasks import prefect_tasks
    from tasks.stages import acquire

    return (
        _plan_step(),
        Step(
            acquire.SPEC,
            prefect_tasks.acquire_task,
            lambda cfg, src: cfg.acquire,
            inputs=("plan",),
            runtime=lambda src: {"quiet": bool(src.get("quiet", False))},
        ),
        *_photogrammetry_steps(),
        _report_step(("plan", *_REPORT_INPUTS)),
    )


def replay_pipeline() -> tuple[Step, ...]:
    """`ivmp reprocess`: the acquisition replays stored images (no plan, no devices); the rig
    comes from `calibrate.rig_file` (or the adjustment calibrates it: `calibrate.mode=self`)."""
    from tasks import prefect_tasks
    from tasks.stages import acquire

    return (
        Step(acquire.SPEC, prefect_tasks.acquire_task, lambda cfg, src: cfg.acquire),
        *_photogrammetry_steps(),
        _report_step(_REPORT_INPUTS),
    )


def observation_pipeline() -> tuple[Step, ...]:
    """`ivmp demo --simulate observations`: plan -> acquire (projected centres, no devices, no
    images) -> calibrate (projected plate dots) -> reconstruct -> adjust -> flatness -> report.
    No rendering and no extraction: the acquire stage writes the observations the extract stage
    would (`tasks.stages.observe`)."""
    from flows.inspection_config import observation_acquire_params, observation_calibrate_params
    from tasks import prefect_tasks
    from tasks.stages import observe

    observed = ("acquire", "calibrate")
    return (
        _plan_step(),
        Step(
            observe.ACQUIRE_SPEC,
            prefect_tasks.observe_task,
            lambda cfg, src: observation_acquire_params(cfg),
            inputs=("plan",),
        ),
        Step(
            observe.CALIBRATE_SPEC,
            prefect_tasks.observe_calibrate_task,
            lambda cfg, src: observation_calibrate_params(cfg),
        ),
        *_points_steps(observed),
        _report_step(("acquire", "calibrate", "reconstruct", "adjust", "flatness")),
    )


def network_pipeline() -> tuple[Step, ...]:
    """`ivmp network`: network_import (the project's files, keyed by their sha256) ->
    network_orient (reconstruct from scratch) -> network_adjust (free network, photogrammetric
    camera) -> flatness -> report."""
    from flows.network_config import orient_params
    from tasks import prefect_tasks
    from tasks.stages import network_adjust, network_import

    return (
        Step(
            network_import.SPEC,
            prefect_tasks.network_import_task,
            lambda cfg, src: network_import.NetworkSource(**src["network"]),
            runtime=lambda src: {"paths": src["network_paths"]},
        ),
        Step(
            network_adjust.ORIENT_SPEC,
            prefect_tasks.network_orient_task,
            lambda cfg, src: orient_params(cfg),
            inputs=("network_import",),
        ),
        Step(
            network_adjust.ADJUST_SPEC,
            prefect_tasks.network_adjust_task,
            lambda cfg, src: cfg.network,
            inputs=("network_import", "network_orient"),
        ),
        _flatness_step(("network_adjust",), lambda cfg, src: cfg.flatness),
        _report_step(("network_adjust", "flatness")),
    )


def sweep_pipeline(base: tuple[Step, ...]) -> tuple[Step, ...]:
    """`<base>:sweep` (`ivmp sweep`): the base's stages up to the points, then the sweep, which
    reads what the base's flatness stage reads."""
    from tasks import prefect_tasks
    from tasks.stages import sweep as sweep_stage

    names = [s.name for s in base]
    flat = base[names.index("flatness")]
    sweep = Step(
        sweep_stage.SPEC,
        prefect_tasks.sweep_task,
        lambda cfg, src: sweep_stage.SweepParams(settings=tuple(src["sweep_settings"])),
        inputs=flat.inputs,
    )
    return (*base[: names.index("flatness")], sweep)


PIPELINES: dict[str, Callable[[], tuple[Step, ...]]] = {
    "points": points_pipeline,
    "inspection": inspection_pipeline,
    "replay": replay_pipeline,
    "observations": observation_pipeline,
    "network": network_pipeline,
}


def pipeline_steps(pipeline: str) -> tuple[Step, ...]:
    """Steps of a recorded pipeline name: one of `PIPELINES`, or `<base>:sweep`."""
    from tasks.storage.store import StoreError

    base, _, variant = pipeline.partition(":")
    if base not in PIPELINES or variant not in ("", "sweep"):
        raise StoreError(f"unknown pipeline {pipeline!r}")
    steps = PIPELINES[base]()
    return sweep_pipeline(steps) if variant else steps


def stage_names(pipeline: str) -> list[str]:
    return [s.name for s in pipeline_steps(pipeline)]


# -- the steps the inspection pipelines share ----------------------------------------------------

_REPORT_INPUTS = ("acquire", "calibrate", "extract", "reconstruct", "adjust", "flatness")


def _plan_step() -> Step:
    from flows.inspection_config import plan_params
    from tasks import prefect_tasks
    from tasks.stages import plan

    return Step(plan.SPEC, prefect_tasks.plan_task, lambda cfg, src: plan_params(cfg))


def _photogrammetry_steps() -> tuple[Step, ...]:
    """calibrate -> extract -> reconstruct -> adjust -> flatness on acquired images."""
    from flows.inspection_config import calibrate_params
    from tasks import prefect_tasks
    from tasks.stages import calibrate, extract

    return (
        Step(calibrate.SPEC, prefect_tasks.calibrate_task, lambda cfg, src: calibrate_params(cfg)),
        Step(
            extract.SPEC,
            prefect_tasks.extract_task,
            lambda cfg, src: cfg.extract,
            inputs=("acquire",),
        ),
        *_points_steps(("acquire", "calibrate", "extract")),
    )


def _points_steps(observed: tuple[str, ...]) -> tuple[Step, ...]:
    """reconstruct -> adjust -> flatness on the stages that hold the observations and the rig."""
    from flows.inspection_config import adjust_params
    from tasks import prefect_tasks
    from tasks.stages import adjust, reconstruct

    return (
        Step(
            reconstruct.SPEC,
            prefect_tasks.reconstruct_task,
            lambda cfg, src: cfg.reconstruct,
            inputs=observed,
        ),
        Step(
            adjust.SPEC,
            prefect_tasks.adjust_task,
            lambda cfg, src: adjust_params(cfg),
            inputs=(*observed, "reconstruct"),
        ),
        # [flatness] less its target selection, which is the adjust stage's
        _flatness_step(("adjust",), lambda cfg, src: cfg.flatness.params()),
    )


def _flatness_step(inputs: tuple[str, ...], params: Callable[[Any, Any], Any]) -> Step:
    from tasks import prefect_tasks
    from tasks.stages import flatness as flatness_stage

    return Step(flatness_stage.SPEC, prefect_tasks.flatness_task, params, inputs=inputs)


def _report_step(inputs: tuple[str, ...]) -> Step:
    from tasks import prefect_tasks
    from tasks.stages import report as report_stage

    return Step(
        report_stage.SPEC,
        prefect_tasks.report_task,
        lambda cfg, src: report_stage.stage_params(cfg, dict(src)),
        inputs=inputs,
    )
