"""Observation-level plate campaign: the calibration a simulated run gets without rendering.

The calibrate stage's plate presentations (`calibration_views.plate_views`), the dot centres
projected with the simulation's true cameras plus Gaussian noise of ``noise_px`` (plate dots of
28 mm, ~40 px: assumed like the panel's small targets, 0.02 px), then
`calibrate_rig_from_views` as the stage runs it (OpenCV mono + stereo). Used by bench/accuracy.py
and by `ivmp demo --simulate observations`; the true cameras only take the pictures.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.calibration.binocular import (
    CalibrationParams,
    RigCalibration,
    calibrate_rig_from_views,
)
from ivmp_core.calibration.board import BoardNotFound, BoardView
from ivmp_core.geometry.camera_model import Rig, project
from ivmp_core.geometry.kinematics import invert
from ivmp_core.simulation.calibration_views import (
    PlateParams,
    ViewParams,
    plate_scene,
    plate_views,
)

PLATE_NOISE_PX = 0.02


def projected_plate_views(
    cameras: Rig, plate: PlateParams, views: ViewParams, noise_px: float, seed: int
) -> dict[str, list[BoardView]]:
    """Each camera's noisy projected dot centres in every presentation, as found boards."""
    dots = plate_scene(plate)
    ij = np.column_stack([(dots.target_id - 1) % plate.cols, (dots.target_id - 1) // plate.cols])
    rng = np.random.default_rng(5000 + seed)
    found: dict[str, list[BoardView]] = {"main": [], "assistant": []}
    for view in plate_views(cameras, plate, views):
        for cam in ("main", "assistant"):
            cam_from_world = cameras.cam_from_rig(cam) @ invert(view.world_from_rig)
            uv, _ = project(dots.centre_mm, cam_from_world, cameras.intrinsics(cam))
            uv = uv + rng.normal(0, noise_px, uv.shape)
            found[cam].append(BoardView(board_ij=ij.astype(np.int64), image_px=uv, method="sim"))
    return found


def calibrate_projected_plates(
    cameras: Rig,
    plate: PlateParams,
    views: ViewParams,
    seed: int,
    noise_px: float = PLATE_NOISE_PX,
    params: CalibrationParams | None = None,
) -> tuple[RigCalibration, list[tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]]]:
    """The rig calibration from an observation-level plate campaign (module docstring), and the
    (main, assistant) boards of each presentation it used."""
    found = projected_plate_views(cameras, plate, views, noise_px, seed)
    sizes = [(c.width_px, c.height_px) for c in (cameras.main, cameras.assistant)]
    names = [f"view{k:02d}" for k in range(len(found["main"]))]
    cal = calibrate_rig_from_views(
        found["main"], found["assistant"], plate.board(), sizes[0], sizes[1], names, params
    )
    pairs: list[tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]] = list(
        zip(found["main"], found["assistant"], strict=True)
    )
    return cal, pairs
