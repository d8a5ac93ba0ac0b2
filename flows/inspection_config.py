"""Configuration of a full inspection run (`ivmp demo`): scene, rig, plan, acquire, ... report."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.geometry.camera_model import Rig, default_rig
from ivmp_core.params import Params
from ivmp_core.photogrammetry.bundle_adjustment import AdjustParams
from ivmp_core.photogrammetry.reconstruction import ReconstructParams
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from ivmp_core.planning.path_plan import PlanParams
from ivmp_core.simulation.scene import SceneParams, build_scene
from ivmp_core.targets.detection import ExtractionParams
from tasks.calibrate_params import CalibrateParams
from tasks.stage_params import AcquireParams, ReportParams


class AdjustConfig(AdjustParams):
    """`[adjust]`: the adjustment's parameters and the scale-bar certificates.

    ``scale_bars`` None: in a simulation, the certificates of the scene's bars (end-target codes
    and certified lengths, what the bar's certificate says; never their true lengths); in a run
    on real images, no bars. A list: exactly these certificates.
    """

    scale_bars: tuple[ScaleBarSpec, ...] | None = None

    def params(self) -> AdjustParams:
        return AdjustParams.model_validate(self.model_dump(exclude={"scale_bars"}))


class InspectionConfig(Params):
    scene: SceneParams = SceneParams()
    camera_profile: Literal["full", "quick"] = "full"
    rig: Rig | None = (
        None  # None: the simulated rig of `camera_profile` (resolved when a run starts)
    )
    plan: PlanParams = PlanParams()
    acquire: AcquireParams = AcquireParams()
    calibrate: CalibrateParams = CalibrateParams()
    extract: ExtractionParams = ExtractionParams()
    reconstruct: ReconstructParams = ReconstructParams()
    adjust: AdjustConfig = AdjustConfig()
    flatness: FlatnessParams = FlatnessParams()
    report: ReportParams = ReportParams()
    # Refuse a scene whose predicted memory exceeds this before the run starts
    # (`flows.memory_limit`); None: the machine's physical memory.
    memory_limit_mb: float | None = Field(default=None, gt=0.0)

    def resolved(self) -> InspectionConfig:
        """The config with the rig made explicit, so that run.json says exactly what was used."""
        if self.rig is not None:
            return self
        return self.model_copy(update={"rig": default_rig(self.camera_profile)})

    @property
    def simulated(self) -> bool:
        """The images are rendered by the simulator (so a plate campaign can be simulated too)."""
        return self.acquire.simulate and self.acquire.replay is None

    def scale_bars(self) -> tuple[ScaleBarSpec, ...]:
        """The bar certificates the adjustment uses (see `AdjustConfig.scale_bars`)."""
        if self.adjust.scale_bars is not None:
            return self.adjust.scale_bars
        if not self.simulated:
            return ()
        return tuple(
            ScaleBarSpec(
                bar_id=b.bar_id,
                target_id_a=str(b.target_id_a),
                target_id_b=str(b.target_id_b),
                certified_length_mm=b.certified_length_mm,
            )
            for b in build_scene(self.scene).bars
        )
