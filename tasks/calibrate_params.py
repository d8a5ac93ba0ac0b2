"""Parameters of the `calibrate` stage, kept free of Prefect (the CLI loads configs before it
points Prefect at a server; importing Prefect first would start a temporary one)."""

from __future__ import annotations

from typing import Literal

from ivmp_core.calibration.binocular import CalibrationParams
from ivmp_core.calibration.self_calibration import SelfCalibrationParams
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.params import Params
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.imaging import RenderParams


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
