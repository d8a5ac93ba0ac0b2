"""Stages `acquire` and `calibrate` of `ivmp demo --simulate observations`: no devices, no images.

An observation-level simulation for networks too large to render (thousands of targets):

- `acquire` (observation level): the planned stations, each perturbed by the platform's
  positioning error (seeded, 1-sigma `pose_error_mm` per axis and `pose_error_deg` per axis),
  and `simulate_observations`: every target a camera sees well enough becomes one observation at
  the centroid of its image plus Gaussian noise of extraction's measured size (`noise_px`, 0.015
  px at full resolution, bench/extract.py; times the binning of a binned camera). Writes
  `images.parquet` (the index; `path` and `sha256` empty: no image file exists),
  `observations.parquet` (what the extract stage would write; reconstruct and adjust read it
  here), `simulation.json` (the label the report and the CLI show) and the truth tables
  `truth_targets.parquet`, `truth_scale_bars.parquet`, read by the report's simulation check only.
- `calibrate` (observation level): `plate_observations.calibrate_projected_plates`, the
  simulated plate campaign's dot centres projected instead of rendered; writes `rig.json` and the
  quality tables like the calibrate stage.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pydantic import Field

from ivmp_core.calibration.binocular import CalibrationParams
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.geometry.kinematics import rotation_from_rotvec
from ivmp_core.params import Params
from ivmp_core.planning.path_plan import planned_pose
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams, plate_views
from ivmp_core.simulation.observations import ObservationNoise, simulate_observations
from ivmp_core.simulation.plate_observations import PLATE_NOISE_PX, calibrate_projected_plates
from ivmp_core.simulation.scene import SceneParams, build_scene
from tasks.progress import Progress
from tasks.stage import StageResult, StageSpec, run_stage_naming_errors
from tasks.storage.scene_truth import write_scene_truth
from tasks.storage.schemas import (
    CALIBRATION_QUALITY,
    CALIBRATION_VIEWS,
    IMAGES,
    OBSERVATIONS,
    STATIONS,
)
from tasks.storage.stage_outputs import (
    RIG_FILE,
    calibration_quality_rows,
    calibration_view_rows,
)
from tasks.storage.store import StageRef, StageWriter, Store

LABEL = "observation-level simulation (no devices, no rendering, no extraction)"
DESCRIPTION = (
    "projected target centres (the centroid of each dot's image) with extraction's measured "
    "noise model, at the planned stations with simulated platform positioning errors; the plate "
    "calibration likewise from projected dot centres"
)
SIMULATION_FILE = "simulation.json"
# Extraction's full-resolution centre RMSE (bench/extract.py); scaled by a binned camera's binning.
EXTRACTION_NOISE_PX = 0.015


class ObservationAcquireParams(Params):
    """`acquire` at observation level: noise, positioning errors and the seed."""

    noise_px: float = Field(default=EXTRACTION_NOISE_PX, gt=0.0, le=10.0, allow_inf_nan=False)
    pose_error_mm: float = Field(default=2.0, ge=0.0, le=100.0, allow_inf_nan=False)
    pose_error_deg: float = Field(default=0.05, ge=0.0, le=5.0, allow_inf_nan=False)
    seed: int = Field(default=0, ge=0)


class ObservationCalibrateParams(Params):
    """`calibrate` at observation level: the true cameras take the pictures, nothing reads them."""

    cameras: Rig
    plate: PlateParams = PlateParams()
    views: ViewParams = ViewParams()
    noise_px: float = Field(default=PLATE_NOISE_PX, gt=0.0, le=10.0, allow_inf_nan=False)
    calibration: CalibrationParams = CalibrationParams()
    seed: int = 0


# Versions apart from the rendering acquire's. 102: the observations state the distorted dot's
# semi-axes and edge width 0 (what an ideal ellipse fit of an unblurred dot measures; adjust v11).
ACQUIRE_SPEC = StageSpec("acquire", 102)
CALIBRATE_SPEC = StageSpec("calibrate", 101)


def _acquire(
    writer: StageWriter, params: ObservationAcquireParams, inputs: dict[str, StageRef], store: Store
) -> None:
    plan_ref = inputs["plan"]
    plan_params = store.read_manifest(plan_ref)["parameters"]
    scene = build_scene(SceneParams.model_validate(plan_params["scene"]))
    rig = Rig.model_validate(plan_params["rig"])
    stations = store.read_table(plan_ref, STATIONS)
    rng = np.random.default_rng(params.seed)
    poses = {}
    for record in stations.to_dict(orient="records"):
        row = {str(k): v for k, v in record.items()}
        d = np.eye(4)
        d[:3, :3] = rotation_from_rotvec(rng.normal(0, np.radians(params.pose_error_deg), 3))
        d[:3, 3] = rng.normal(0, params.pose_error_mm, 3)
        poses[int(row["station_id"])] = planned_pose(row) @ d
    bar = Progress("acquire (observation level)", 1, unit="network")
    noise = ObservationNoise(noise_px=params.noise_px, seed=params.seed)
    sim = simulate_observations(scene, rig, poses, noise)
    bar.update(1)
    bar.close()
    images = sim.images.assign(path="", sha256="", bit_depth=np.int64(0))
    writer.write_table(IMAGES, images[IMAGES.column_names])
    writer.write_table(OBSERVATIONS, sim.observations[OBSERVATIONS.column_names])
    write_scene_truth(writer, scene)
    writer.write_json(
        SIMULATION_FILE,
        {
            "simulation": "observations",
            "label": LABEL,
            "description": DESCRIPTION,
            "noise_px": params.noise_px,
            "n_images": int(len(images)),
            "n_observations": int(len(sim.observations)),
        },
    )


def _calibrate(
    writer: StageWriter,
    params: ObservationCalibrateParams,
    inputs: dict[str, StageRef],
    store: Store,
) -> None:
    cams = params.cameras
    cal, found = calibrate_projected_plates(
        cams, params.plate, params.views, params.seed, params.noise_px, params.calibration
    )
    out = cal.to_dict()
    for cam in CAMERAS:
        out[cam]["width_px"] = int(cams.intrinsics(cam).width_px)
        out[cam]["height_px"] = int(cams.intrinsics(cam).height_px)
    out["source"] = "simulated plate campaign, observation level (projected dot centres)"
    writer.write_json(RIG_FILE, out)
    writer.write_table(CALIBRATION_QUALITY, pd.DataFrame(calibration_quality_rows(out)))
    views = plate_views(cams, params.plate, params.views)
    writer.write_table(CALIBRATION_VIEWS, calibration_view_rows(cal, views, found))


def run_acquire(
    store_root: str,
    params: ObservationAcquireParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), ACQUIRE_SPEC, params, inputs, _acquire, refresh=refresh
    )


def run_calibrate(
    store_root: str,
    params: ObservationCalibrateParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), CALIBRATE_SPEC, params, inputs, _calibrate, refresh=refresh
    )


def stage_label(acquire_dir: str | Path) -> dict[str, Any] | None:
    """The `simulation.json` of an acquire stage directory, or None (rendered or real images)."""
    path = Path(acquire_dir) / SIMULATION_FILE
    return json.loads(path.read_text()) if path.is_file() else None
