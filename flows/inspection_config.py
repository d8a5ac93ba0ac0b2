"""Configuration of a full inspection run (`ivmp demo`): scene, rig, plan, acquire, extract, ..."""

from __future__ import annotations

from typing import Literal

from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.geometry.camera_model import Rig, default_rig
from ivmp_core.params import Params
from ivmp_core.planning.path_plan import PlanParams
from ivmp_core.simulation.scene import SceneParams
from ivmp_core.targets.detection import ExtractionParams
from tasks.stage_params import AcquireParams, ReportParams


class InspectionConfig(Params):
    scene: SceneParams = SceneParams()
    camera_profile: Literal["full", "quick"] = "full"
    rig: Rig | None = (
        None  # None: the simulated rig of `camera_profile` (resolved when a run starts)
    )
    plan: PlanParams = PlanParams()
    acquire: AcquireParams = AcquireParams()
    extract: ExtractionParams = ExtractionParams()
    flatness: FlatnessParams = FlatnessParams()
    report: ReportParams = ReportParams()

    def resolved(self) -> InspectionConfig:
        """The config with the rig made explicit, so that run.json says exactly what was used."""
        if self.rig is not None:
            return self
        return self.model_copy(update={"rig": default_rig(self.camera_profile)})
