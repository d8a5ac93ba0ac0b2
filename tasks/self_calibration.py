"""Self-calibration (`calibrate.mode = "self"`) across the stages, for campaigns without a
calibration: the calibrate stage stores a starting rig (intrinsics from EXIF or config keys,
`ivmp_core.calibration.self_calibration.initial_intrinsics`; on a simulated run from the
simulated cameras' nominal lens and sensor; a placeholder relative pose), the
reconstruct stage replaces the relative pose by the robust mean of the registered stations'
(`relative_pose_from_stations`), refines that rig by one self-calibrating adjustment of a
first reconstruction (`bootstrapped_rig`), matches again with it and stores it as
`rig_initial.json`, and the adjust stage
starts from that rig and refines intrinsics and relative pose (rig-constrained, self-
calibrating; scale free: bars or known distances fix it, else it is recorded as unknown).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from PIL import Image

from ivmp_core.calibration.self_calibration import (
    SelfCalibrationParams,
    coded_correspondences,
    initial_intrinsics,
    relative_pose_from_stations,
)
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, CameraIntrinsics, Rig

SELF_FILE = "self_calibration.json"  # in the calibrate stage: the mode and the starting values
INITIAL_RIG_FILE = "rig_initial.json"  # in the reconstruct stage: the rig with its relative pose
EXIF_FOCAL_LENGTH = 37386
FIRST_PASS_TOLERANCE_PX = 10.0  # `bootstrapped_rig`'s registration acceptance
FIRST_PASS_MAX_FOCAL_CHANGE = 0.05  # beyond it the first pass diverged: its rig is not used


def exif_focal_mm(path: str | Path) -> float | None:
    """EXIF FocalLength of an image file in mm, or None when it has none."""
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            value = exif.get_ifd(0x8769).get(EXIF_FOCAL_LENGTH) or exif.get(EXIF_FOCAL_LENGTH)
    except (OSError, ValueError):
        return None
    try:
        return float(value) if value else None
    except (TypeError, ValueError):
        return None


def starting_rig(replay: Any, params: SelfCalibrationParams) -> tuple[Rig, dict[str, Any]]:
    """The starting rig of a replay's cameras (first image of each) and where its values came
    from. Raises InputError (one line) when a focal length or a sensor size is missing."""
    cams: dict[str, CameraIntrinsics] = {}
    sources: dict[str, Any] = {}
    for cam in CAMERAS:
        first = next((f for f in replay.files if f.camera == cam), None)
        if first is None:
            raise InputError(f"calibrate.mode=self: no {cam}-camera image")
        with Image.open(first.path) as im:
            width, height = im.size
        exif = exif_focal_mm(first.path)
        cams[cam] = initial_intrinsics(
            width, height, params, exif_focal_mm=exif, label=f"{Path(first.path).name}"
        )
        sources[cam] = {
            "image": first.path,
            "focal_length_mm": params.focal_length_mm or exif,
            "focal_length_from": "config" if params.focal_length_mm else "EXIF",
            "fx_px": cams[cam].fx_px,
        }
    rig = Rig(main=cams["main"], assistant=cams["assistant"], t_mm=(-params.baseline_mm, 0.0, 0.0))
    return rig, sources


def simulated_starting_rig(
    cameras: Rig, params: SelfCalibrationParams
) -> tuple[Rig, dict[str, Any]]:
    """The starting rig of a simulated run (`ivmp demo --set calibrate.mode=self`) from what
    the simulated cameras' EXIF and data sheet would say, never from their true calibration:
    the lens's nominal focal length (EXIF FocalLength, whole mm: a prime lens reports its
    nominal value), the sensor width (image size x pixel pitch) and the image size. The
    principal point starts at the image centre, distortion at zero, and the relative pose is
    a placeholder that the reconstruct stage replaces by the registered stations' robust mean,
    as on real photographs. `calibrate.nominal` keys win over these values when set."""
    cams: dict[str, CameraIntrinsics] = {}
    sources: dict[str, Any] = {}
    for cam in CAMERAS:
        sim = cameras.intrinsics(cam)
        exif_focal = float(round(sim.focal_mm))
        sensor_width_mm = sim.width_px * sim.pixel_um / 1000.0
        cams[cam] = initial_intrinsics(
            sim.width_px,
            sim.height_px,
            params,
            exif_focal_mm=exif_focal,
            exif_sensor_width_mm=sensor_width_mm,
            label=f"simulated {cam} camera",
        )
        sources[cam] = {
            "image": f"simulated {cam} camera ({sim.width_px} x {sim.height_px} px)",
            "focal_length_mm": params.focal_length_mm or exif_focal,
            "focal_length_from": "config" if params.focal_length_mm else "nominal lens",
            "fx_px": cams[cam].fx_px,
        }
    rig = Rig(main=cams["main"], assistant=cams["assistant"], t_mm=(-params.baseline_mm, 0.0, 0.0))
    return rig, sources


def rig_json(rig: Rig, source: str) -> dict[str, Any]:
    """A rig in the `ivmp calibrate --json` layout that `tasks.storage.stage_outputs.read_rig` reads."""
    out: dict[str, Any] = {"source": source}
    for cam in CAMERAS:
        c = rig.intrinsics(cam)
        out[cam] = {
            "fx": c.fx_px,
            "fy": c.fy_px,
            "cx": c.cx_px,
            "cy": c.cy_px,
            "dist": list(c.dist),
            "width_px": c.width_px,
            "height_px": c.height_px,
        }
    out["assistant_from_main"] = {"R": [list(r) for r in rig.R], "t_mm": list(rig.t_mm)}
    return out


def self_calibration_of(calibrate_dir: str | Path) -> SelfCalibrationParams | None:
    """The self-calibration parameters when the calibrate stage is in self mode, else None."""
    path = Path(calibrate_dir) / SELF_FILE
    if not path.is_file():
        return None
    return SelfCalibrationParams.model_validate(json.loads(path.read_text())["parameters"])


def with_station_relative_pose(
    rig: Rig, observations: pd.DataFrame, images: pd.DataFrame, params: SelfCalibrationParams
) -> tuple[Rig, dict[str, Any]]:
    """`rig` with the relative pose from the stations, and a JSON record of each station's."""
    pairs = coded_correspondences(observations, images)
    pose = relative_pose_from_stations(pairs, rig.main, rig.assistant, params)
    new = rig.model_copy(
        update={
            "R": tuple(tuple(float(v) for v in row) for row in pose.R),
            "t_mm": tuple(float(v) for v in pose.t_mm),
        }
    )
    kept = pose.kept
    record = {
        "stations": [
            {
                "station_id": int(s),
                "n_inliers": int(n),
                "rotation_off_deg": float(a),
                "direction_off_deg": float(d),
                "used": bool(k),
            }
            for s, n, a, d, k in zip(
                pose.station_ids,
                pose.n_inliers,
                pose.angles_deg,
                pose.direction_deg,
                kept,
                strict=True,
            )
        ],
        "rotation_spread_deg": float(np.sqrt(np.mean(pose.angles_deg[kept] ** 2))),
        "direction_spread_deg": float(np.sqrt(np.mean(pose.direction_deg[kept] ** 2))),
        "baseline_mm": params.baseline_mm,
        "scale": "nominal baseline (unknown until scale bars or distances fix it)",
    }
    return new, record


def bootstrapped_rig(
    rig: Rig, observations: pd.DataFrame, images: pd.DataFrame, recon_params: Any
) -> tuple[Rig, dict[str, Any]]:
    """`rig` (the stations' relative pose on the nominal intrinsics) refined by one
    self-calibrating adjustment of a first reconstruction, and a JSON record of it.

    The nominal start has no distortion, so uncoded targets near the image edges do not match
    (quick demo: 165 of 195 targets, a few left on two rays with 10x the others' sigma); the
    reconstruct stage then matches again with this rig, and adjust self-calibrates from it.
    Without bars the scale of this pass is free: the baseline is put back to its nominal
    length. A failed pass keeps `rig` (recorded, not an error)."""
    from ivmp_core.photogrammetry.adjust_params import AdjustParams
    from ivmp_core.photogrammetry.bundle_adjustment import adjust
    from ivmp_core.photogrammetry.reconstruction import reconstruct

    params = AdjustParams(
        refine_sensor_from_rig=True,
        refine_focal_length=True,
        refine_principal_point=True,
        refine_distortion=True,
        propagate_calibration=False,
        compute_covariance=False,
        eccentricity_passes=0,
    )
    # The nominal rig is off by the lens's distortion (at full resolution some 100 px in the
    # corners, 1.7 px RMS on a station's coded targets): the first pass accepts a rig fit and
    # stations that far off (RANSAC and matching keep their tolerances); its matches only
    # start the self-calibration.
    tol = FIRST_PASS_TOLERANCE_PX
    loose = recon_params.model_copy(
        update={
            "rig_fit_min_px": max(recon_params.rig_fit_min_px, tol),
            "max_station_rms_px": max(recon_params.max_station_rms_px, tol),
        }
    )
    try:
        first = reconstruct(observations, images, rig, loose, rough_rig=True)
        res = adjust(observations, images, rig, first.poses, first.tracks, first.points, (), params)
    except (InputError, ValueError) as exc:  # ValueError: a diverged camera (pydantic)
        return rig, {"applied": False, "reason": str(exc).splitlines()[0]}
    moved = max(abs(res.rig.intrinsics(c).fx_px / rig.intrinsics(c).fx_px - 1.0) for c in CAMERAS)
    if not moved < FIRST_PASS_MAX_FOCAL_CHANGE:
        return rig, {"applied": False, "reason": f"focal length moved by {moved:.1%}"}
    t = np.asarray(res.rig.t_mm, dtype=float)
    t *= float(np.linalg.norm(rig.t_mm)) / float(np.linalg.norm(t))
    new = res.rig.model_copy(update={"t_mm": tuple(float(v) for v in t)})
    return new, {
        "applied": True,
        "first_pass_points": int(len(first.points)),
        "first_pass_registered": int(first.poses["registered"].sum()),
        "sigma0": float(res.summary["sigma0"]),
        "n_rejected": int(res.summary["n_rejected"]),
    }


def read_initial_rig(reconstruct_dir: str | Path) -> Rig | None:
    """The rig the reconstruct stage initialised by self-calibration, or None."""
    path = Path(reconstruct_dir) / INITIAL_RIG_FILE
    if not path.is_file():
        return None
    from tasks.sources.rig_file import rig_from_calibration

    return rig_from_calibration(json.loads(path.read_text()), str(path))
