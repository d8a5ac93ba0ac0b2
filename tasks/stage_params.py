"""Parameter models of stages that have no core counterpart (kept free of Prefect imports)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from devices.camera import CameraConfig, CameraSettings
from devices.config import DevicesConfig
from devices.sim.cli import quick_config
from ivmp_core.params import Params
from ivmp_core.simulation.imaging import RenderParams


class ReportParams(Params):
    """`[report]`: the inspection report. Without `tolerance_mm` the verdict says so (never pass)."""

    title: str = Field(default="IVMP flatness inspection", min_length=1, max_length=200)
    tolerance_mm: float | None = Field(default=None, gt=0.0, le=1000.0, allow_inf_nan=False)
    figure_dpi: int = Field(default=110, ge=50, le=300)
    max_table_rows: int = Field(default=200, ge=10, le=100_000)  # long tables are cut on the page


class ReplayFile(Params):
    """One stored image to replay: where it is, what it must hash to, which camera and station."""

    path: str
    sha256: str
    camera: Literal["main", "assistant"]
    station_id: int


class ReplaySource(Params):
    """A stored acquisition replayed instead of driving devices (reprocessing past images)."""

    files: tuple[ReplayFile, ...]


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
