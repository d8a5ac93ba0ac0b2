"""Parameters of the bundle adjustment (`bundle_adjustment.adjust`) and its QA gates; in their own
module so that the tables and checks the adjustment uses import them without importing it."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ivmp_core.params import Params
from ivmp_core.photogrammetry.scale_bars import ScaleBarGateParams


class AdjustParams(Params):
    """``[adjust]`` parameters. Defaults: the paper's rig-constrained, calibrated adjustment."""

    refine_sensor_from_rig: bool = False  # True: baseline free, scale from the bars
    refine_focal_length: bool = False  # self-calibration per camera: fx, fy
    refine_principal_point: bool = False  # cx, cy
    refine_distortion: bool = False  # k1, k2, p1, p2, k3 (in the weighted steps, see below)
    # Per-image intrinsics: each image's offset from its camera's value ("f": fx and fy
    # together, the principal distance; "cx", "cy"), unknowns of the weighted steps, of the
    # rejection's judgement and of the covariance. For a hand-held camera whose focus (and
    # so its principal distance) moves between exposures; each needs its camera's value free
    # (refine_focal_length for "f", refine_principal_point for "cx", "cy").
    per_image_intrinsics: tuple[Literal["f", "cx", "cy"], ...] = ()
    loss: Literal["huber", "cauchy", "soft_l1", "trivial"] = "huber"
    loss_scale_sigmas: float = Field(default=3.0, gt=0.0, le=1000.0, allow_inf_nan=False)
    reject_k: float = Field(default=5.0, ge=2.0, le=100.0, allow_inf_nan=False)
    max_rejection_rounds: int = Field(default=10, ge=0, le=100)
    # Never reject more than this fraction of the observations in all (the worst first): a
    # small reject_k would otherwise shed ~13 % of good observations per round (the Rayleigh
    # tail beyond 2 sigma) until nothing determines the network. The QA gate
    # max_rejected_fraction (2 %) still fails a run that rejects this much.
    max_reject_fraction: float = Field(default=0.1, gt=0.0, le=0.5, allow_inf_nan=False)
    max_solver_iterations: int = Field(default=100, ge=1, le=10000)
    weighted_steps: int = Field(default=3, ge=0, le=20)
    fixed_station: int | None = Field(default=None, ge=0)
    min_rays: int = Field(default=2, ge=2, le=100)
    compute_covariance: bool = True
    # With no bar or known distance the network's scale is undetermined and would drift with
    # the run's parameters: the adjusted network is then scaled so that the refined rig
    # baseline has this length (None: the input rig's), so that the relative values of
    # scale-free runs of one rig share one unit. The adjust stage passes the self-calibration's
    # nominal baseline (calibrate.nominal.baseline_mm).
    scale_free_baseline_mm: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    eccentricity_passes: int = Field(default=2, ge=0, le=10)
    """Correct the image points for perspective eccentricity (`eccentricity`) and step the
    weighted adjustment again, this many times; 0 = adjust the ellipse centres as measured."""
    eccentricity_neighbours: int = Field(default=8, ge=3, le=100)
    propagate_calibration: bool = True
    # Weight each observation by extraction's full 2x2 centre covariance (an oblique target's
    # ellipse is centred worse along its major axis); False: by sigma_px alone.
    anisotropic_weights: bool = True
    """Add the calibration's covariance (when it has one) to the points' covariance."""
    # QA gates
    sigma0_min: float = Field(default=0.5, gt=0.0, le=100.0, allow_inf_nan=False)
    sigma0_max: float = Field(default=2.0, gt=0.0, le=100.0, allow_inf_nan=False)
    max_rms_px: float = Field(default=0.5, gt=0.0, le=100.0, allow_inf_nan=False)
    max_rejected_fraction: float = Field(default=0.02, ge=0.0, le=1.0, allow_inf_nan=False)
    min_rays_gate: int = Field(default=3, ge=2, le=100)
    bar_gate: ScaleBarGateParams = ScaleBarGateParams()
