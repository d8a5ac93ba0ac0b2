"""Parameter models of stages that have no core counterpart (kept free of Prefect imports)."""

from __future__ import annotations

from typing import Literal

from devices.camera import CameraConfig, CameraSettings
from devices.config import DevicesConfig
from devices.sim.cli import quick_config
from ivmp_core.params import Params
from ivmp_core.simulation.imaging import RenderParams
from tasks.report_params import ReportParams as ReportParams  # its own module: light import


class ReplayFile(Params):
    """One stored image to replay: where it is, what it must hash to, which camera and station."""

    path: str
    sha256: str
    camera: Literal["main", "assistant"]
    station_id: int
    frame: str | None = None  # the frame label the file was paired by (name or EXIF time)


class ExcludedFile(Params):
    """A stored image left out of a replay, and why (e.g. its frame has one camera only)."""

    path: str
    reason: str


class ReplaySource(Params):
    """A stored acquisition replayed instead of driving devices (reprocessing past images)."""

    files: tuple[ReplayFile, ...]
    excluded: tuple[ExcludedFile, ...] = ()


class AcquireParams(Params):
    """`[acquire]`: devices (simulated on ptys, or real ports), cameras, rendering, seed."""

    # True: start the device simulators and render at the achieved pose (with truth). False: the
    # ports of `devices` and the camera backends of `cameras` (a "sim" backend then renders at
    # the pose the devices read back).
    simulate: bool = True
    devices: DevicesConfig = DevicesConfig()
    time_scale: float = 50.0  # simulated seconds per wall second (simulation only)
    camera: CameraSettings = CameraSettings()
    cameras: CameraConfig = CameraConfig()
    render: RenderParams = RenderParams()
    image_format: Literal["png", "tiff"] = "png"
    seed: int = 0
    replay: ReplaySource | None = None  # set: replay stored images, no devices, no plan

    def fast_simulation(self) -> AcquireParams:
        """Simulated physics `time_scale` x faster, driver timeouts and polling tightened to match
        (ptys answer in milliseconds): for demos and tests with simulated devices."""
        return self.model_copy(update={"devices": quick_config(self.devices, self.time_scale)})
