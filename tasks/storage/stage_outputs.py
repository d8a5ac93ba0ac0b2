"""Readers of stored stage outputs, shared by the stages, the audits and the benches.

A stage module imports no other stage module: what one stage reads of another's directory (the
calibrate stage's `rig.json`, the run's observations and image index, the upstream points3d,
the adjust stage's surface selection) is read here, once, and so are the rows of the calibrate
stage's tables that both calibrate stages (the rendered one and the observation-level one) write.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from ivmp_core.calibration.binocular import INTRINSIC_NAMES, RigCalibration
from ivmp_core.calibration.board import BoardNotFound, BoardView
from ivmp_core.calibration.rig_quality import COVARIANCE_PARAMETERS
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.simulation.calibration_views import CalibrationView
from tasks.self_calibration import read_initial_rig
from tasks.sources.rig_file import rig_from_calibration
from tasks.storage.schemas import (
    CALIBRATION_VIEWS,
    IMAGES,
    OBSERVATIONS,
    RECON_POINTS,
    RECON_POSES,
    TRACKS,
)
from tasks.storage.store import StageRef, Store

RIG_FILE = "rig.json"  # in the calibrate stage: the processing rig (`ivmp calibrate --json` form)
SURFACE_SUMMARY = "surface_selection.json"  # written by the adjust stage beside points3d
IMAGE_COLUMNS = ["image_id", "station_id", "camera", "width_px", "height_px"]


# -- the calibrate stage -------------------------------------------------------------------------
def read_rig_covariance(stage_dir: str | Path) -> np.ndarray | None:
    """The calibration's (24, 24) covariance (`rig_quality.COVARIANCE_PARAMETERS`) from a
    calibrate stage directory, or None when the calibration has none (an older file)."""
    obj = json.loads((Path(stage_dir) / RIG_FILE).read_text())
    cov = obj.get("covariance")
    if not isinstance(cov, dict) or list(cov.get("parameters", [])) != list(COVARIANCE_PARAMETERS):
        return None
    matrix = np.asarray(cov.get("matrix"), dtype=np.float64)
    return matrix if matrix.shape == (24, 24) and np.all(np.isfinite(matrix)) else None


def read_rig(stage_dir: str | Path) -> Rig:
    """The processing rig of a calibrate stage directory."""
    path = Path(stage_dir) / RIG_FILE
    try:
        obj = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: unreadable rig calibration ({exc})") from None
    return rig_from_calibration(obj, str(path))


# -- tables --------------------------------------------------------------------------------------
def calibration_quality_rows(cal: dict[str, Any]) -> list[dict[str, Any]]:
    """The `calibration_quality` rows of a rig in the `rig.json` layout: every parameter with its
    sigma, then the fit statistics."""
    rows: list[dict[str, Any]] = []
    for cam in CAMERAS:
        c = cal[cam]
        std = c.get("std", {})
        values = [c["fx"], c["fy"], c["cx"], c["cy"], *c["dist"]]
        for name, value in zip(INTRINSIC_NAMES, values, strict=True):
            unit = "px" if name in ("fx", "fy", "cx", "cy") else "1"
            rows.append(
                {
                    "camera": cam,
                    "parameter": name,
                    "value": float(value),
                    "sigma": float(std.get(name, np.nan)),
                    "unit": unit,
                }
            )
    x = cal["assistant_from_main"]
    rvec = cv2.Rodrigues(np.asarray(x["R"], dtype=float))[0].ravel()
    rstd = x.get("rotation_vector_std_deg", [np.nan] * 3)
    tstd = x.get("t_mm_std", [np.nan] * 3)
    for k, axis in enumerate("xyz"):
        rows.append(
            {
                "camera": "rig",
                "parameter": f"r{axis}",
                "value": float(np.degrees(rvec[k])),
                "sigma": float(rstd[k]),
                "unit": "deg",
            }
        )
    for k, axis in enumerate("xyz"):
        rows.append(
            {
                "camera": "rig",
                "parameter": f"t{axis}",
                "value": float(x["t_mm"][k]),
                "sigma": float(tstd[k]),
                "unit": "mm",
            }
        )
    for name, unit in (("rms_px", "px"), ("epipolar_rms_px", "px"), ("baseline_mm", "mm")):
        if name in cal:
            sigma = cal.get("baseline_mm_std", np.nan) if name == "baseline_mm" else np.nan
            rows.append(
                {
                    "camera": "rig",
                    "parameter": name.removesuffix("_px").removesuffix("_mm"),
                    "value": float(cal[name]),
                    "sigma": float(sigma),
                    "unit": unit,
                }
            )
    cov = cal.get("covariance") or {}
    for name in ("residual_sigma_px", "centring_floor_px"):  # what the covariance is scaled by
        if name in cov:
            rows.append(
                {
                    "camera": "rig",
                    "parameter": name.removesuffix("_px"),
                    "value": float(cov[name]),
                    "sigma": float("nan"),
                    "unit": "px",
                }
            )
    return rows


def calibration_view_rows(
    cal: RigCalibration,
    views: list[CalibrationView],
    found: list[tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]],
) -> pd.DataFrame:
    """The `calibration_views` table: one row per plate presentation, used or why not."""
    names = [f"view{k:02d}" for k in range(len(views))]
    used = {name: i for i, name in enumerate(cal.pairs)}
    rejected = dict(cal.rejected)
    rows = []
    for k, (name, view, pair) in enumerate(zip(names, views, found, strict=True)):
        i = used.get(name)
        rows.append(
            {
                "view": k,
                "distance_mm": view.distance_mm,
                "tilt_deg": view.tilt_deg,
                "main_points": len(pair[0].board_ij) if isinstance(pair[0], BoardView) else 0,
                "assistant_points": len(pair[1].board_ij) if isinstance(pair[1], BoardView) else 0,
                "used": i is not None,
                "reason": None if i is not None else rejected.get(name, "not used"),
                "main_rms_px": float(cal.per_pair_rms_px[i, 0]) if i is not None else np.nan,
                "assistant_rms_px": float(cal.per_pair_rms_px[i, 1]) if i is not None else np.nan,
            }
        )
    return pd.DataFrame(rows, columns=CALIBRATION_VIEWS.column_names)


# -- the run's observations and the points ---------------------------------------------------
def stage_inputs(store: Store, inputs: dict[str, StageRef]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(observations, images) of the run: the extract table as stored (an observation-level
    acquisition writes it itself, `tasks.stages.observe`), the image index."""
    observations = store.read_table(inputs.get("extract", inputs["acquire"]), OBSERVATIONS)
    images = store.read_table(inputs["acquire"], IMAGES)[IMAGE_COLUMNS]
    return observations, images


def surface_points(points: pd.DataFrame) -> pd.DataFrame:
    """The rows of a points3d table that enter the flatness (on_surface), in stored order."""
    return points[points["on_surface"].astype(bool)].reset_index(drop=True)


def points_input(inputs: dict[str, StageRef]) -> StageRef:
    """The one upstream stage that provides points3d (`adjust` in an inspection, `points` on
    import, `network_adjust` for an imported target network)."""
    for name in ("adjust", "network_adjust", "points"):
        if name in inputs:
            return inputs[name]
    raise KeyError("flatness needs an 'adjust' or 'points' input")


def excluded_targets(points: pd.DataFrame, source_dir: str | Path) -> dict[str, str]:
    """{target_id: reason} of the points3d rows left out of the flatness, with the reason the
    adjust stage's surface selection recorded (else a generic one)."""
    path = Path(source_dir) / SURFACE_SUMMARY
    stored = json.loads(path.read_text()).get("reasons", {}) if path.is_file() else {}
    off = points.loc[~points["on_surface"].astype(bool), "target_id"].astype(str)
    return {t: str(stored.get(t, "on_surface is false in points3d")) for t in off}


# -- the adjust stage's inputs -------------------------------------------------------------------
@dataclass(frozen=True)
class AdjustInputs:
    """What the bundle adjustment reads of a run's stored stages (the `adjust` stage and the
    benches that rerun it): the tables as stored, the rig it starts from and its covariance."""

    observations: pd.DataFrame
    images: pd.DataFrame
    rig: Rig  # the self-calibration's initial rig when reconstruct made one, else calibrate's
    rig_covariance: np.ndarray | None  # (24, 24) of the calibration, None when it has none
    recon_poses: pd.DataFrame
    tracks: pd.DataFrame
    recon_points: pd.DataFrame


def adjust_inputs(store: Store, inputs: dict[str, StageRef]) -> AdjustInputs:
    """The adjust stage's inputs from the run's acquire/extract, calibrate and reconstruct stages."""
    observations, images = stage_inputs(store, inputs)
    recon = inputs["reconstruct"]
    return AdjustInputs(
        observations=observations,
        images=images,
        rig=read_initial_rig(recon.dir) or read_rig(inputs["calibrate"].dir),
        rig_covariance=read_rig_covariance(inputs["calibrate"].dir),
        recon_poses=store.read_table(recon, RECON_POSES),
        tracks=store.read_table(recon, TRACKS),
        recon_points=store.read_table(recon, RECON_POINTS),
    )
