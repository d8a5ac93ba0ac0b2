"""Stage `calibrate`: the processing rig (both cameras' intrinsics + distortion, assistant_from_main).

Reads, for a real campaign: the JSON that `ivmp calibrate --json` wrote (config key
`calibrate.rig_file`), through the store's outside-input check (its sha256 is in the key).
For a simulated inspection: nothing upstream; it does what a user does before a campaign: the
simulator renders stereo views of a dot plate (`ivmp_core.simulation.calibration_views`, with the
simulation's true cameras, the panel images' noise and blur), and
`ivmp_core.calibration.binocular.calibrate_rig_from_views` turns them into the rig. The true
cameras are only the simulator's camera model here, as in `acquire`; nothing reads a truth table.

Writes: `rig.json` (the `ivmp calibrate --json` form: rms_px, main/assistant {fx, fy, cx, cy,
dist, std, width_px, height_px}, assistant_from_main {R, t_mm, t_mm_std, ...}), a copy of the
source file for file runs (`source_rig.json`), `calibration_uncertainty` ("present" or
"absent": a file without covariance; the adjustment then cannot propagate it), `calibration_quality.parquet` (every parameter
with its sigma and the fit statistics) and `calibration_views.parquet` (one row per pair).
`read_rig(stage_dir)` gives the `Rig` that reconstruct and adjust use.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
from prefect import task
from pydantic import ValidationError

from ivmp_core.calibration.binocular import (
    INTRINSIC_NAMES,
    PIXEL_CONVENTION,
    RigCalibration,
    calibrate_rig_from_views,
)
from ivmp_core.calibration.board import BoardNotFound, BoardView
from ivmp_core.calibration.rig_quality import COVARIANCE_PARAMETERS
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, CameraIntrinsics, Rig
from ivmp_core.params import describe_validation_error
from ivmp_core.simulation.calibration_views import (
    CalibrationView,
    campaign_exposure,
    plate_views,
)
from ivmp_core.simulation.imaging import RenderParams
from tasks import compute_pool
from tasks.calibrate_params import CalibrateParams, CalibrateStageParams, SimulatedCampaign
from tasks.cpu_work import plate_view_boards
from tasks.fan_out import map_items
from tasks.progress import Progress
from tasks.rig_file import DISTORTION_MODEL, check_conventions, covariance_status
from tasks.schemas import CALIBRATION_QUALITY, CALIBRATION_VIEWS
from tasks.stage import StageResult, StageSpec, run_stage_naming_errors, stage_task_options
from tasks.store import OutsideInput, StageRef, StageWriter, Store, sha256_file

RIG_FILE = "rig.json"


def stage_params(
    config: CalibrateParams,
    cameras: Rig,
    render: RenderParams,
    seed: int,
    simulated: bool,
    replay: Any = None,
) -> CalibrateStageParams:
    """The stage parameters for a run: the file's path and hash taken now, the campaign, or
    (self mode, on a replay) the starting rig from the images' EXIF and the config.

    Raises InputError when images are not simulated and no calibration file is configured.
    """
    if config.mode == "self":
        if replay is None:
            raise InputError(
                "calibrate.mode=self needs stored photographs (ivmp reprocess); a simulated "
                "run calibrates on its plate"
            )
        from tasks.self_calibration import starting_rig

        rig, sources = starting_rig(replay, config.nominal)
        note = "; ".join(
            f"{c}: f {s['focal_length_mm']:g} mm from {s['focal_length_from']}, "
            f"fx {s['fx_px']:.1f} px"
            for c, s in sources.items()
        )
        return CalibrateStageParams(self_rig=rig, self_params=config.nominal, self_note=note)
    if config.rig_file is not None:
        path = Path(config.rig_file).expanduser().resolve()
        if not path.is_file():
            raise InputError(f"calibrate.rig_file {config.rig_file}: file not found")
        return CalibrateStageParams(
            rig_file=str(path), rig_file_sha256=sha256_file(path), calibration=config.calibration
        )
    if not simulated:
        raise InputError(
            "real images need a rig calibration: set calibrate.rig_file to the JSON of "
            "`ivmp calibrate --json`"
        )
    views = config.views.model_copy(update={"seed": seed})
    campaign = SimulatedCampaign(
        cameras=cameras, plate=config.plate, views=views, render=render, seed=seed
    )
    return CalibrateStageParams(campaign=campaign, calibration=config.calibration)


def _outside(params: CalibrateStageParams, runtime: Mapping[str, Any]) -> list[OutsideInput]:
    if params.rig_file is None or params.rig_file_sha256 is None:
        return []
    return [OutsideInput("rig_file", params.rig_file, params.rig_file_sha256)]


# v3: refuses a rig file's foreign pixel convention / distortion model or invalid covariance;
# rig.json records calibration_uncertainty (present | absent).
SPEC = StageSpec("calibrate", 3, outside=_outside)


# -- the calibration JSON ------------------------------------------------------------------------
def _camera(obj: Any, name: str, where: str) -> CameraIntrinsics:
    if not isinstance(obj, dict):
        raise InputError(f"{where}: no '{name}' camera object: not an `ivmp calibrate` result")
    size = obj.get("image_size_px")
    width = obj.get("width_px", size[0] if isinstance(size, list) and len(size) == 2 else None)
    height = obj.get("height_px", size[1] if isinstance(size, list) and len(size) == 2 else None)
    try:
        return CameraIntrinsics(
            width_px=int(width),  # type: ignore[arg-type]
            height_px=int(height),  # type: ignore[arg-type]
            fx_px=float(obj["fx"]),
            fy_px=float(obj["fy"]),
            cx_px=float(obj["cx"]),
            cy_px=float(obj["cy"]),
            dist=tuple(float(d) for d in obj["dist"]),  # type: ignore[arg-type]
        )
    except ValidationError as exc:  # a value out of range: name the field, in one line
        raise InputError(f"{where}: camera '{name}': {describe_validation_error(exc)}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"{where}: camera '{name}' lacks a valid {exc} (fx, fy, cx, cy, dist with 5 terms, "
            "image size): not an `ivmp calibrate` result"
        ) from None


def rig_from_calibration(obj: Any, where: str) -> Rig:
    """The `Rig` of an `ivmp calibrate --json` object (or of a stored `rig.json`).

    Raises InputError (naming ``where``) for anything that is not such an object.
    """
    if not isinstance(obj, dict) or not {"main", "assistant", "assistant_from_main"} <= set(obj):
        raise InputError(
            f"{where}: not a rig calibration (needs main, assistant and assistant_from_main, "
            "as `ivmp calibrate --json` writes)"
        )
    xform = obj["assistant_from_main"]
    try:
        rot = np.asarray(xform["R"], dtype=float)
        t = np.asarray(xform["t_mm"], dtype=float)
        if rot.shape != (3, 3) or t.shape != (3,) or not np.all(np.isfinite(rot)):
            raise ValueError
        return Rig(
            main=_camera(obj["main"], "main", where),
            assistant=_camera(obj["assistant"], "assistant", where),
            R=tuple(tuple(float(v) for v in row) for row in rot),  # type: ignore[arg-type]
            t_mm=tuple(float(v) for v in t),  # type: ignore[arg-type]
        )
    except ValidationError as exc:
        raise InputError(f"{where}: {describe_validation_error(exc)}") from None
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(
            f"{where}: assistant_from_main needs R (3 x 3 rotation) and t_mm (3 values)"
        ) from None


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
def _quality_rows(cal: dict[str, Any]) -> list[dict[str, Any]]:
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
    return rows


def _view_rows(
    cal: RigCalibration,
    views: list[CalibrationView],
    found: list[tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]],
) -> pd.DataFrame:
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


# -- the simulated campaign ----------------------------------------------------------------------
def _simulate(writer: StageWriter, params: CalibrateStageParams) -> None:
    campaign = params.campaign
    assert campaign is not None
    views = plate_views(campaign.cameras, campaign.plate, campaign.views)
    exposed = campaign_exposure(
        campaign.cameras, campaign.plate, views, campaign.render, campaign.views.max_dot_fill
    )
    campaign = campaign.model_copy(update={"render": exposed})
    found = map_items(
        _view_task,
        list(enumerate(views)),
        campaign,
        progress=Progress("calibrate", len(views), unit="plate view"),
    )
    names = [f"view{k:02d}" for k in range(len(views))]
    sizes = [
        (campaign.cameras.intrinsics(c).width_px, campaign.cameras.intrinsics(c).height_px)
        for c in CAMERAS
    ]
    # In a worker process too: the solve holds the GIL, and the acquisition (the simulated
    # devices answer on threads of this process) may be running beside it.
    cal = compute_pool.run(
        calibrate_rig_from_views,
        [m for m, _ in found],
        [a for _, a in found],
        campaign.plate.board(),
        sizes[0],
        sizes[1],
        names,
        params.calibration,
    )
    out = cal.to_dict()
    for cam, (w, h) in zip(CAMERAS, sizes, strict=True):
        out[cam]["width_px"], out[cam]["height_px"] = int(w), int(h)
    out["source"] = "simulated plate campaign"
    out["calibration_uncertainty"] = "absent" if out.get("covariance") is None else "present"
    writer.write_json(RIG_FILE, out)
    writer.write_table(CALIBRATION_QUALITY, pd.DataFrame(_quality_rows(out)))
    writer.write_table(CALIBRATION_VIEWS, _view_rows(cal, views, found))


@task(name="calibration-view", task_run_name="calibration-view-{item[0]}")
def _view_task(
    item: tuple[int, CalibrationView], campaign: SimulatedCampaign
) -> tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]:
    """One plate presentation (index, pose): both cameras' images, the plate found in each."""
    index, view = item
    return compute_pool.run(plate_view_boards, index, view, campaign)


def _from_file(writer: StageWriter, params: CalibrateStageParams) -> None:
    data = writer.read_outside("rig_file")
    where = str(params.rig_file)
    try:
        obj = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{where}: not JSON, so not an `ivmp calibrate --json` result") from None
    rig = rig_from_calibration(obj, where)
    assumed = check_conventions(obj, where)
    out = dict(obj)
    out["calibration_uncertainty"] = covariance_status(obj, where)
    out["pixel_convention"], out["distortion_model"] = PIXEL_CONVENTION, DISTORTION_MODEL
    if assumed:
        out["conventions_assumed"] = assumed  # the file does not say: IVMP's are assumed
    for cam in CAMERAS:
        intr = rig.intrinsics(cam)
        out[cam] = {**obj[cam], "width_px": intr.width_px, "height_px": intr.height_px}
    out["source"] = f"calibration file (sha256 {params.rig_file_sha256})"
    writer.write_json(RIG_FILE, out)
    writer.file("source_rig.json").write_bytes(data)
    writer.write_table(CALIBRATION_QUALITY, pd.DataFrame(_quality_rows(out)))
    per_pair = obj.get("per_pair_rms_px") or {}
    rows = [
        {
            "view": k,
            "distance_mm": np.nan,
            "tilt_deg": np.nan,
            "main_points": 0,
            "assistant_points": 0,
            "used": True,
            "reason": None,
            "main_rms_px": float(e.get("main", np.nan)),
            "assistant_rms_px": float(e.get("assistant", np.nan)),
        }
        for k, e in enumerate(per_pair.values())
        if isinstance(e, dict)
    ]
    writer.write_table(
        CALIBRATION_VIEWS, pd.DataFrame(rows, columns=CALIBRATION_VIEWS.column_names)
    )


def _compute(
    writer: StageWriter, params: CalibrateStageParams, inputs: dict[str, StageRef], store: Store
) -> None:
    if params.self_rig is not None and params.self_params is not None:
        from tasks.self_calibration import SELF_FILE, rig_json

        writer.write_json(
            RIG_FILE, rig_json(params.self_rig, f"self-calibration start: {params.self_note}")
        )
        writer.write_json(
            SELF_FILE,
            {
                "mode": "self",
                "note": params.self_note,
                "parameters": params.self_params.model_dump(),
            },
        )
        writer.write_table(
            CALIBRATION_QUALITY, pd.DataFrame(_quality_rows(rig_json(params.self_rig, "")))
        )
        writer.write_table(CALIBRATION_VIEWS, pd.DataFrame(columns=CALIBRATION_VIEWS.column_names))
    elif params.rig_file is not None:
        _from_file(writer, params)
    elif params.campaign is not None:
        _simulate(writer, params)
    else:
        raise InputError("calibrate: neither a calibration file nor a simulated campaign")


@task(**stage_task_options(SPEC))
def calibrate_task(
    store_root: str,
    params: CalibrateStageParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh
    )
