"""Parameters of the initial reconstruction (`reconstruction.reconstruct`): registration,
matching, triangulation; in their own module so that registration and matching import them
without importing the reconstruction that calls them."""

from __future__ import annotations

from pydantic import Field, model_validator

from ivmp_core.params import Params


class ReconstructParams(Params):
    """Registration and matching settings; tolerances in px on the image, angles in deg."""

    min_first_station_targets: int = Field(default=5, ge=3, le=10000)
    min_coded_targets: int = Field(default=5, ge=3, le=10000)  # known ones, for RANSAC
    ransac_max_error_px: float = Field(default=3.0, gt=0.0, le=100.0)
    ransac_confidence: float = Field(default=0.9999, gt=0.0, lt=1.0)
    ransac_min_trials: int = Field(default=100, ge=1, le=10_000_000)
    ransac_max_trials: int = Field(default=100_000, ge=1, le=10_000_000)
    min_inlier_ratio: float = Field(default=0.5, gt=0.0, le=1.0)  # of a station's coded obs
    max_station_rms_px: float = Field(default=2.0, gt=0.0, le=100.0)
    rig_fit_sigma_factor: float = Field(default=20.0, gt=0.0, le=10000.0)
    rig_fit_min_px: float = Field(default=0.5, gt=0.0, le=100.0)
    # A first-estimate rig (self-calibration): limit >= this x the stations' median fit RMS.
    rough_rig_fit_factor: float = Field(default=3.0, ge=1.0, le=100.0)
    min_triangulation_angle_deg: float = Field(default=2.0, ge=0.0, le=90.0)
    tolerance_sigma_factor: float = Field(default=6.0, gt=0.0, le=100.0)
    epipolar_min_tolerance_px: float = Field(default=1.0, gt=0.0, le=100.0)
    projection_min_tolerance_px: float = Field(default=2.0, gt=0.0, le=100.0)
    max_tolerance_px: float = Field(default=5.0, gt=0.0, le=100.0)
    min_support_images: int = Field(default=2, ge=1, le=1000)
    merge_distance_mm: float = Field(default=5.0, gt=0.0, le=1000.0)  # one target, two tracks
    split_merge_mm: float = Field(default=40.0, ge=0.0, le=1000.0)  # ... if they reproject as one
    min_track_images: int = Field(default=3, ge=2, le=1000)
    guided_search_px: float = Field(default=15.0, gt=0.0, le=1000.0)
    guided_match_mm: float = Field(default=5.0, gt=0.0, le=1000.0)  # angle votes, 3D
    min_guided_points: int = Field(default=12, ge=6, le=100000)
    default_sigma_px: float = Field(default=0.05, gt=0.0, le=10.0)  # rows without sigma_px
    seed: int = Field(default=0, ge=0, le=2**31 - 1)

    @model_validator(mode="after")
    def _check(self) -> ReconstructParams:
        if max(self.epipolar_min_tolerance_px, self.projection_min_tolerance_px) > (
            self.max_tolerance_px
        ):
            raise ValueError("a minimum tolerance exceeds max_tolerance_px")
        if self.ransac_min_trials > self.ransac_max_trials:
            raise ValueError("ransac_min_trials exceeds ransac_max_trials")
        return self
