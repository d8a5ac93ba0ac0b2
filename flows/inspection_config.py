"""Configuration of a full inspection run (`ivmp demo`): scene, rig, plan, acquire, ... report."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator

from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.flatness.surface_membership import SurfaceParams, SurfaceSelectionParams
from ivmp_core.geometry.camera_model import Rig, default_rig
from ivmp_core.params import Params
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from ivmp_core.planning.path_plan import PlanParams
from ivmp_core.simulation.scene import SceneParams, build_scene
from ivmp_core.targets.detection import ExtractionParams
from tasks.stages.acquire import AcquireParams
from tasks.stages.calibrate import CalibrateParams
from tasks.stages.report import ReportParams


class AdjustConfig(AdjustParams):
    """`[adjust]`: the adjustment's parameters and the scale-bar certificates.

    ``scale_bars`` None: in a simulation, the certificates of the scene's bars (end-target codes
    and certified lengths, what the bar's certificate says; never their true lengths); in a run
    on real images, no bars. A list: exactly these certificates.
    """

    scale_bars: tuple[ScaleBarSpec, ...] | None = None
    # None: self-calibrate distortion on the job when the plan is designed to a target
    # (`InspectionConfig.resolved`, docs/network_design.md), else keep the calibration's.
    refine_distortion: bool | None = None  # type: ignore[assignment]
    # Known distances between surface targets: [id_a, id_b, distance_mm, sigma_mm] each.
    scale_distances: tuple[tuple[str, str, float, float], ...] = ()

    @field_validator("scale_distances", mode="before")
    @classmethod
    def _distance_ids_as_text(cls, v: object) -> object:
        if isinstance(v, list | tuple):
            return tuple(
                tuple(str(x) if i < 2 and isinstance(x, int) else x for i, x in enumerate(d))
                if isinstance(d, list | tuple)
                else d
                for d in v
            )
        return v

    def params(self) -> AdjustParams:
        """The adjustment's parameters (an unresolved ``refine_distortion`` counts as off:
        every run resolves it first, `InspectionConfig.resolved`)."""
        data = self.model_dump(exclude={"scale_bars", "scale_distances"})
        data["refine_distortion"] = bool(data["refine_distortion"])
        return AdjustParams.model_validate(data)

    def distance_specs(self) -> tuple[ScaleBarSpec, ...]:
        """`scale_distances` as certificates of kind "distance" (ids 1001, 1002, ...)."""
        return tuple(
            ScaleBarSpec(
                bar_id=1001 + i,
                target_id_a=a,
                target_id_b=b,
                certified_length_mm=mm,
                certificate_u_mm=u,
                kind="distance",
            )
            for i, (a, b, mm, u) in enumerate(self.scale_distances)
        )


class FlatnessConfig(FlatnessParams):
    """`[flatness]`: the flatness stage's parameters and which targets enter it.

    ``surface`` (the automatic on-surface test), ``exclude`` and ``include`` (target ids forced
    out / in) are applied where points3d is written (the adjust stage: its `on_surface`
    column), so changing them takes effect from the adjust stage (`rerun --from adjust`).
    """

    surface: SurfaceParams = SurfaceParams()
    exclude: tuple[str, ...] = ()
    include: tuple[str, ...] = ()

    @field_validator("exclude", "include", mode="before")
    @classmethod
    def _ids_as_text(cls, v: object) -> object:
        # Coded target ids are numbers in a TOML list ([55, 61]); points3d stores them as text.
        if isinstance(v, list | tuple):
            return tuple(str(x) if isinstance(x, int) and not isinstance(x, bool) else x for x in v)
        return v

    def params(self) -> FlatnessParams:
        return FlatnessParams.model_validate(
            self.model_dump(exclude={"surface", "exclude", "include"})
        )

    def selection(self) -> SurfaceSelectionParams:
        return SurfaceSelectionParams(
            surface=self.surface, exclude=self.exclude, include=self.include
        )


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
    flatness: FlatnessConfig = FlatnessConfig()
    report: ReportParams = ReportParams()
    # Refuse a scene whose predicted memory exceeds this before the run starts
    # (`flows.memory_limit`); None: the machine's physical memory.
    memory_limit_mb: float | None = Field(default=None, gt=0.0)

    def resolved(self) -> InspectionConfig:
        """The config with the rig and `adjust.refine_distortion` made explicit, so that
        run.json says exactly what was used. A plan designed to a target self-calibrates the
        distortion on the job: its many converging, rolled images determine it, and so absorb
        the panel's own field-dependent centring bias (the dot edges' blur over the lens's
        vignetting, which differs from the plate's), which the plate calibration cannot
        (docs/network_design.md, "On-the-job distortion")."""
        update: dict[str, object] = {}
        if self.rig is None:
            update["rig"] = default_rig(self.camera_profile)
        if self.adjust.refine_distortion is None:
            designed = self.plan.target_flatness_u_mm is not None
            update["adjust"] = self.adjust.model_copy(update={"refine_distortion": designed})
        return self.model_copy(update=update) if update else self

    @property
    def simulated(self) -> bool:
        """The images are rendered by the simulator (so a plate campaign can be simulated too)."""
        return self.acquire.simulate and self.acquire.replay is None

    def scale_bars(self) -> tuple[ScaleBarSpec, ...]:
        """The bar certificates the adjustment uses (see `AdjustConfig.scale_bars`), then the
        known distances (`AdjustConfig.scale_distances`)."""
        return self._bar_specs() + self.adjust.distance_specs()

    def _bar_specs(self) -> tuple[ScaleBarSpec, ...]:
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


# -- config -> stage parameters: each stage's once, read from the sections above ----------------
# (the stage modules are imported here, not at the top: they import Prefect, which must not load
# before `use_server` has set its API URL)


def plan_params(cfg: InspectionConfig) -> Any:
    """The plan stage's `PlanStageParams` of a resolved config (`ivmp plan` predicts from it)."""
    from tasks.stages import plan

    assert cfg.rig is not None, "the config is resolved before a run starts"
    return plan.PlanStageParams(
        scene=cfg.scene,
        rig=cfg.rig,
        plan=cfg.plan,
        kinematics=plan.kinematics_from(cfg.acquire.devices),
        plate=cfg.calibrate.plate,
        views=cfg.calibrate.views,
        predict=plan.PredictionParams(
            calibration_mode=cfg.calibrate.mode,
            free_distortion=bool(cfg.adjust.refine_distortion),
        ),
    )


def calibrate_params(cfg: InspectionConfig) -> Any:
    """The calibrate stage's `CalibrateStageParams`: the rig file, the simulated plate campaign
    or (self mode, on a replay) the starting rig."""
    from tasks.stages import calibrate

    assert cfg.rig is not None, "the config is resolved before a run starts"
    return calibrate.stage_params(
        cfg.calibrate,
        cfg.rig,
        cfg.acquire.render,
        cfg.acquire.seed,
        cfg.simulated,
        replay=cfg.acquire.replay,
    )


def adjust_params(cfg: InspectionConfig) -> Any:
    """The adjust stage's `AdjustStageParams`: `[adjust]` (in self mode with every intrinsic and
    the relative pose refined: no calibration, the adjustment calibrates the rig), the bar
    certificates and known distances (`scale_bars`), and `[flatness]`'s target selection."""
    from tasks.stages import adjust

    params = cfg.adjust.params()
    if cfg.calibrate.mode == "self":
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


def observation_acquire_params(cfg: InspectionConfig) -> Any:
    """`--simulate observations`: extraction's noise at the camera profile's binning."""
    from ivmp_core.geometry.camera_model import PROFILES
    from tasks.stages import observe

    binning = PROFILES[cfg.camera_profile].binning
    return observe.ObservationAcquireParams(
        noise_px=observe.EXTRACTION_NOISE_PX * binning, seed=cfg.acquire.seed
    )


def observation_calibrate_params(cfg: InspectionConfig) -> Any:
    """`--simulate observations`: the plate campaign's projected dots, seeded by the run."""
    from tasks.stages import observe

    assert cfg.rig is not None, "the config is resolved before a run starts"
    views = cfg.calibrate.views.model_copy(update={"seed": cfg.acquire.seed})
    return observe.ObservationCalibrateParams(
        cameras=cfg.rig,
        plate=cfg.calibrate.plate,
        views=views,
        calibration=cfg.calibrate.calibration,
        seed=cfg.acquire.seed,
    )
