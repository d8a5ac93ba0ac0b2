"""The inspection pipeline, one line per stage (imported on demand: it pulls in devices, OpenCV).

Built so far: plan -> acquire -> extract. reconstruct -> adjust -> flatness -> report follow
as their stages land (flatness and report already exist and take `adjust`'s points3d).
"""

from __future__ import annotations

from flows.step import Step
from tasks import acquire, extract, plan

INSPECTION_PIPELINE: tuple[Step, ...] = (
    Step(
        plan.SPEC,
        plan.plan_task,
        lambda cfg, src: plan.PlanStageParams(scene=cfg.scene, rig=cfg.rig, plan=cfg.plan),
    ),
    Step(
        acquire.SPEC,
        acquire.acquire_task,
        lambda cfg, src: cfg.acquire,
        inputs=("plan",),
        runtime=lambda src: {"quiet": bool(src.get("quiet", False))},
    ),
    Step(extract.SPEC, extract.extract_task, lambda cfg, src: cfg.extract, inputs=("acquire",)),
)

# Reprocessing stored images: the acquisition replays them (no plan, no devices).
REPLAY_PIPELINE: tuple[Step, ...] = (
    Step(acquire.SPEC, acquire.acquire_task, lambda cfg, src: cfg.acquire),
    INSPECTION_PIPELINE[2],
)

NOT_BUILT: tuple[str, ...] = ("reconstruct", "adjust")
