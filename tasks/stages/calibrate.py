"""Stage `calibrate`: the processing rig (both cameras' intrinsics + distortion, assistant_from_main).

Reads, for a real campaign: the JSON that `ivmp calibrate --json` wrote (config key
`calibrate.rig_file`), through the store's outside-input check (its sha256 is in the key).
For a simulated inspection: nothing upstream; it does what a user does before a campaign: the
simulator renders stereo views of a dot plate (`ivmp_core.simulation.calibration_views`, with the
simulation's true cameras, the panel images' noise and blur), and
`ivmp_core.calibration.binocular.calibrate_rig_from_views` turns them into the rig. The true
cameras are only the simulator's camera model here, as in `acquire`; nothing reads a truth table.
Self mode (`calibrate.mode = "self"`, replayed or simulated): no campaign; `rig.json` is the
starting rig (`tasks.self_calibration`) that reconstruct and adjust refine.

Writes: `rig.json` (the `ivmp calibrate --json` form: rms_px, main/assistant {fx, fy, cx, cy,
dist, std, width_px, height_px}, assistant_from_main {R, t_mm, t_mm_std, ...}), a copy of the
source file for file runs (`source_rig.json`), `calibration_uncertainty` ("present" or
"absent": a file without covariance; the adjustment then cannot propagate it), `calibration_quality.parquet` (every parameter
with its sigma and the fit statistics) and `calibration_views.parquet` (one row per pair).
`tasks.storage.stage_outputs.read_rig(stage_dir)` gives the `Rig` that reconstruct and adjust use.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from ivmp_core.calibration.binocular import (
    PIXEL_CONVENTION,
    CalibrationParams,
    calibrate_rig_from_views,
)
from ivmp_core.calibration.board import BoardNotFound, BoardView, detect_board
from ivmp_core.calibration.self_calibration import SelfCalibrationParams
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.params import Params
from ivmp_core.simulation.calibration_views import (
    CalibrationView,
    PlateParams,
    ViewParams,
    campaign_exposure,
    plate_views,
    render_plate_view,
)
from ivmp_core.simulation.imaging import RenderParams
from tasks.parallel import compute_pool
from tasks.parallel.fan_out import ItemWork, map_items
from tasks.progress import Progress
from tasks.sources.rig_file import (
    DISTORTION_MODEL,
    check_conventions,
    covariance_status,
    rig_from_calibration,
)
from tasks.stage import StageResult, StageSpec, run_stage_naming_errors
from tasks.storage.schemas import CALIBRATION_QUALITY, CALIBRATION_VIEWS
from tasks.storage.stage_outputs import (
    RIG_FILE,
    calibration_quality_rows,
    calibration_view_rows,
)
from tasks.storage.store import OutsideInput, StageRef, StageWriter, Store, sha256_file


class CalibrateParams(Params):
    """`[calibrate]`: a calibration file (real runs), or the simulated plate campaign."""

    rig_file: str | None = None
    """`ivmp calibrate --json` output; required when the images are not simulated."""
    mode: Literal["campaign", "self"] = "campaign"
    """campaign: a calibration file or the simulated plate; self: self-calibration from the
    inspection's own images (`tasks.self_calibration`), starting from `nominal`."""
    nominal: SelfCalibrationParams = SelfCalibrationParams()
    plate: PlateParams = PlateParams()
    views: ViewParams = ViewParams()
    calibration: CalibrationParams = CalibrationParams()


class SimulatedCampaign(Params):
    """What the simulated campaign depends on: the simulator's cameras, plate, poses, sensor."""

    cameras: Rig  # the simulation's true cameras: they take the pictures, nothing reads them
    plate: PlateParams
    views: ViewParams
    render: RenderParams
    seed: int


class CalibrateStageParams(Params):
    """The stage key's parameters: exactly one of a file (path + sha256) or a campaign."""

    rig_file: str | None = None
    rig_file_sha256: str | None = None
    campaign: SimulatedCampaign | None = None
    calibration: CalibrationParams = CalibrationParams()
    self_rig: Rig | None = None  # self mode: the starting rig (intrinsics from EXIF / config)
    self_params: SelfCalibrationParams | None = None
    self_note: str | None = None  # where the starting values came from


def stage_params(
    config: CalibrateParams,
    cameras: Rig,
    render: RenderParams,
    seed: int,
    simulated: bool,
    replay: Any = None,
) -> CalibrateStageParams:
    """The stage parameters for a run: the file's path and hash taken now, the campaign, or
    (self mode) the starting rig: on a replay from the images' EXIF and the config, on a
    simulated run from the simulated cameras' nominal lens and sensor
    (`tasks.self_calibration.simulated_starting_rig`).

    Raises InputError when images are not simulated and no calibration file is configured.
    """
    if config.mode == "self":  # no plate campaign: the adjustment calibrates the rig
        from tasks.self_calibration import simulated_starting_rig, starting_rig

        if replay is not None:
            rig, sources = starting_rig(replay, config.nominal)
        elif simulated:  # the simulated cameras' nominal lens and sensor, not their truth
            rig, sources = simulated_starting_rig(cameras, config.nominal)
        else:
            raise InputError(
                "calibrate.mode=self needs photographs (ivmp reprocess) or a simulated run"
            )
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
# rig.json records calibration_uncertainty (present | absent). v4: the centring floor in the
# covariance; v5: the plate's dot size measured through the lens (plate_eccentricity).
SPEC = StageSpec("calibrate", 5, outside=_outside)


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
        PLATE_VIEW,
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
    writer.write_table(CALIBRATION_QUALITY, pd.DataFrame(calibration_quality_rows(out)))
    writer.write_table(CALIBRATION_VIEWS, calibration_view_rows(cal, views, found))


def plate_view_boards(
    index: int, view: CalibrationView, campaign: SimulatedCampaign
) -> tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]:
    """Plate presentation `index` at `view`: both cameras' images rendered, the plate found in each."""
    seed = int(np.random.SeedSequence([campaign.seed, 7001, index]).generate_state(1)[0])
    images = render_plate_view(campaign.cameras, campaign.plate, view, campaign.render, seed)
    board = campaign.plate.board()
    return detect_board(images["main"], board), detect_board(images["assistant"], board)


def _plate_view(
    item: tuple[int, CalibrationView], campaign: SimulatedCampaign
) -> tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]:
    """One plate presentation (index, pose): both cameras' images, the plate found in each."""
    index, view = item
    return compute_pool.run(plate_view_boards, index, view, campaign)


PLATE_VIEW = ItemWork(_plate_view, name="calibration-view", run_name="calibration-view-{item[0]}")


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
    writer.write_table(CALIBRATION_QUALITY, pd.DataFrame(calibration_quality_rows(out)))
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
            CALIBRATION_QUALITY,
            pd.DataFrame(calibration_quality_rows(rig_json(params.self_rig, ""))),
        )
        writer.write_table(CALIBRATION_VIEWS, pd.DataFrame(columns=CALIBRATION_VIEWS.column_names))
    elif params.rig_file is not None:
        _from_file(writer, params)
    elif params.campaign is not None:
        _simulate(writer, params)
    else:
        raise InputError("calibrate: neither a calibration file nor a simulated campaign")


def run(
    store_root: str,
    params: CalibrateStageParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh
    )
