"""Camera interface shared by the simulated, replay and real backends.

Life cycle: ``open() -> configure(settings) -> [trigger() -> grab()]* -> close()``; a camera
is also a context manager. ``trigger()`` latches one exposure *now* (a software trigger, or
the moment the trigger box fired for a hardware-triggered camera); ``grab()`` returns the
frame of the oldest trigger not yet grabbed, so triggering both cameras of the rig first and
grabbing afterwards keeps their exposures simultaneous. Backends are chosen by configuration
(`CameraConfig.backend`) through `devices.camera_backends.make_camera`; the real ones import their libraries lazily,
so the package works without the optional extras.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal

import numpy as np
from pydantic import Field

from devices.errors import DeviceError
from ivmp_core.params import Params


class CameraError(DeviceError):
    """A camera failed to open, configure, trigger or deliver a frame (one-line message)."""

    def __init__(self, camera: str, problem: str) -> None:
        super().__init__(f"camera {camera}", None, problem)


class CameraBackendMissingError(CameraError):
    """An optional backend's library (an extra) is not installed."""


class CameraSettings(Params):
    """Exposure settings applied by `Camera.configure`."""

    exposure_us: float = Field(default=10000.0, gt=0.0)
    gain_db: float = Field(default=0.0, ge=0.0, le=48.0)
    trigger: Literal["software", "hardware"] = "software"


@dataclass(frozen=True)
class Frame:
    """One grabbed image: ``image`` (H, W) uint8/uint16 grey; ``frame_id`` counts triggers
    from 0 since `open`; ``timestamp_ns`` is the trigger time (``time.time_ns``); ``meta``
    carries backend extras (simulated: ``truth`` DataFrame and ``cam_from_world`` 4x4;
    replay: ``path``)."""

    image: np.ndarray
    camera: str
    frame_id: int
    timestamp_ns: int
    meta: dict[str, Any] = field(default_factory=dict)


class Camera(abc.ABC):
    """One physical (or simulated) camera."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.settings = CameraSettings()
        self._open = False
        self._triggers = 0

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        """Connect to the camera; idempotent."""
        if not self._open:
            self._open_backend()
            self._open = True
            self._triggers = 0

    def configure(self, settings: CameraSettings) -> None:
        """Apply exposure, gain and trigger mode."""
        self._require_open("configure")
        self._configure_backend(settings)
        self.settings = settings

    def trigger(self) -> None:
        """Latch one exposure now."""
        self._require_open("trigger")
        self._trigger_backend(self._triggers, time.time_ns())
        self._triggers += 1

    def grab(self, timeout_s: float = 10.0) -> Frame:
        """The frame of the oldest pending trigger; `CameraError` if none arrives in time."""
        self._require_open("grab")
        return self._grab_backend(timeout_s)

    def close(self) -> None:
        """Release the camera; idempotent."""
        if self._open:
            try:
                self._close_backend()
            finally:
                self._open = False

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _require_open(self, what: str) -> None:
        if not self._open:
            raise CameraError(self.name, f"{what} before open()")

    @abc.abstractmethod
    def _open_backend(self) -> None: ...

    def _configure_backend(self, settings: CameraSettings) -> None:  # noqa: B027 - optional hook
        """Backends without exposure control accept any settings."""

    @abc.abstractmethod
    def _trigger_backend(self, frame_id: int, timestamp_ns: int) -> None: ...

    @abc.abstractmethod
    def _grab_backend(self, timeout_s: float) -> Frame: ...

    def _close_backend(self) -> None:  # noqa: B027 - optional hook
        """Backends holding no resources need nothing here."""


class CameraConfig(Params):
    """``[camera]`` device configuration: which backend and its connection parameters."""

    backend: Literal["sim", "replay", "opencv", "genicam"] = "sim"
    replay_folder: str | None = None
    replay_pattern: str = "*.png"
    opencv_source: int | str = 0
    genicam_cti: str | None = None
    genicam_serial: str | None = None
    seed: int = 0
