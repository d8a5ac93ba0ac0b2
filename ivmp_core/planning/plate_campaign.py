"""The calibration plate campaign's expected covariance, before any plate view is taken.

The same linearisation as the calibrate stage's (`calibration.rig_quality.rig_std`), at the
true solution, with synthetic residuals of the expected dot error: the calibration is unweighted
least squares with one a-posteriori sigma, so one figure for all the dots is what its
covariance sees. That figure comes from the dots' planned image sizes (an edge fit's sqrt law,
measured on rendered plates; `network_design.PredictionParams.plate_floor_px`), and the
calibrate stage's stated centring floor is added to it in quadrature exactly as there
(`binocular.CENTRING_FLOOR_PX`, `rig_quality`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from ivmp_core.calibration.binocular import CENTRING_FLOOR_PX
from ivmp_core.calibration.rig_quality import rig_std
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig, project
from ivmp_core.geometry.kinematics import invert
from ivmp_core.planning.planned_observations import planned_observations
from ivmp_core.simulation.calibration_views import (
    PlateParams,
    ViewParams,
    plate_scene,
    plate_views,
)
from ivmp_core.simulation.observations import ObservationNoise

if TYPE_CHECKING:
    from ivmp_core.planning.network_design import PredictionParams


def plate_dot_sigma_px(
    rig: Rig, plate: PlateParams, views: ViewParams, params: PredictionParams
) -> float:
    """The plate campaign's expected dot error (px per coordinate): ``plate_sigma_px`` when set,
    else ``plate_floor_px * sqrt(mean(6 / d))`` over the dots' planned minor diameters, both
    times ``plate_sigma_factor``. The calibration is unweighted least squares with one
    a-posteriori sigma, so one figure for all dots is what its covariance sees."""
    if params.plate_sigma_px is not None:
        return params.plate_sigma_px * params.plate_sigma_factor
    shown = {k: v.world_from_rig for k, v in enumerate(plate_views(rig, plate, views))}
    obs = planned_observations(plate_scene(plate), rig, shown, ObservationNoise())
    d = 2.0 * obs["semi_minor_px"].to_numpy(float)
    return params.plate_floor_px * float(np.sqrt(np.mean(6.0 / d))) * params.plate_sigma_factor


def expected_calibration_covariance(
    rig: Rig,
    plate: PlateParams,
    views: ViewParams,
    sigma_px: float,
    centring_floor_px: float = CENTRING_FLOOR_PX,
) -> np.ndarray:
    """The (24, 24) covariance (`rig_quality` order) a plate campaign of ``views`` would give.

    The same linearisation as the calibrate stage's (`rig_std`), at the true solution, with
    every dot seen in both cameras and the stated ``sigma_px`` (per coordinate) as its
    a-posteriori sigma. The synthetic residuals alternate in sign between coordinates and
    between views, so that no dot shows a mean residual over the views (a systematic).
    ``centring_floor_px``: the calibrate stage's systematic centring term (`rig_std`).
    """
    if views.n_views < 3:
        raise InputError(f"a plate campaign needs at least 3 views, got {views.n_views}")
    jj, ii = np.divmod(np.arange(plate.cols * plate.rows), plate.cols)
    obj = np.column_stack([ii * plate.spacing_mm, jj * plate.spacing_mm, np.zeros(len(ii))])
    height = (plate.rows - 1) * plate.spacing_mm + 2 * plate.border_mm
    world_from_board = np.eye(4)
    world_from_board[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    world_from_board[:3, 3] = [
        plate.border_mm,
        0.0,
        plate.stand_height_mm + height - plate.border_mm,
    ]
    dots_w = obj @ world_from_board[:3, :3].T + world_from_board[:3, 3]
    n_res = 2 * 2 * len(obj) * views.n_views
    n_par = 2 * 9 + 6 + 6 * views.n_views
    size = sigma_px * np.sqrt((n_res - n_par) / n_res)
    main_px: list[np.ndarray] = []
    asst_px: list[np.ndarray] = []
    rvecs: list[np.ndarray] = []
    tvecs: list[np.ndarray] = []
    signs = np.where(np.arange(2 * len(obj)).reshape(-1, 2) % 2 == 0, 1.0, -1.0)
    for k, view in enumerate(plate_views(rig, plate, views)):
        rig_from_world = invert(view.world_from_rig)
        for cam, out in (("main", main_px), ("assistant", asst_px)):
            uv, _ = project(dots_w, rig.cam_from_rig(cam) @ rig_from_world, rig.intrinsics(cam))
            out.append(uv + size * signs * (-1.0) ** k)
        main_from_board = rig_from_world @ world_from_board
        rvecs.append(cv2.Rodrigues(main_from_board[:3, :3])[0].ravel())
        tvecs.append(main_from_board[:3, 3])
    cams = tuple(
        (rig.intrinsics(c).matrix, np.asarray(rig.intrinsics(c).dist, float)) for c in CAMERAS
    )
    a_from_m = rig.assistant_from_main
    std = rig_std(
        [obj] * len(rvecs),
        main_px,
        asst_px,
        cams[0],
        cams[1],
        cv2.Rodrigues(a_from_m[:3, :3])[0].ravel(),
        a_from_m[:3, 3],
        rvecs,
        tvecs,
        centring_floor_px=centring_floor_px,
    )
    return std.covariance
