"""Real machine-vision camera through GenICam/GenTL with ``harvesters`` (extra ``genicam``).

Needs a GenTL producer (``.cti`` file) from the camera vendor. Software trigger:
``TriggerSource = Software`` and ``TriggerSoftware.execute()``; hardware trigger (the
trigger box's line): ``TriggerSource = Line1``, and `trigger` only records the time. Frames
are copied out of the acquirer's buffer before it is requeued.
"""

from __future__ import annotations

import collections
from typing import Any

import numpy as np

from devices.camera import Camera, CameraBackendMissingError, CameraError, CameraSettings, Frame


def _harvester_class() -> Any:
    try:
        from harvesters.core import Harvester
    except ImportError as err:
        raise CameraBackendMissingError(
            "genicam", "the GenICam backend needs the 'genicam' extra: pip install 'ivmp[genicam]'"
        ) from err
    return Harvester


# SFNC features IVMP sets on every camera; TriggerSoftware too for software triggering.
REQUIRED_FEATURES = ("ExposureTime", "Gain", "TriggerMode", "TriggerSource")
MONO_FORMATS = ("Mono16", "Mono12", "Mono8")  # preferred first: the most bits


def _set_mono_format(nodes: Any) -> None:
    """Switch the device to a grey pixel format (a colour default such as RGBa8 is not one)."""
    if not nodes.has_node("PixelFormat"):
        return
    current = str(nodes.PixelFormat.value)
    if current.startswith("Mono"):
        return
    available = set(nodes.PixelFormat.symbolics)
    choice = next((f for f in MONO_FORMATS if f in available), None)
    if choice is None:
        raise CameraError("genicam", f"pixel format {current}: no grey format offered")
    nodes.PixelFormat.value = choice


def copy_mono_frame(component: Any) -> np.ndarray:
    """The (H, W) grey image of a harvesters buffer component, copied out of the buffer (which
    the acquirer reuses once released); refuses a colour or packed component."""
    height, width = int(component.height), int(component.width)
    data = np.asarray(component.data)
    if data.size != height * width:
        raise CameraError(
            "genicam",
            f"frame of {data.size} samples for {width} x {height} px: not a grey pixel format",
        )
    return np.array(data.reshape(height, width), copy=True)


class GenICamCamera(Camera):
    """The device with ``serial`` (or the first one) found through the producer ``cti``."""

    def __init__(self, cti: str, name: str, serial: str | None = None) -> None:
        super().__init__(name)
        self._cti = cti
        self._serial = serial
        self._harvester: Any = None
        self._acquirer: Any = None
        self._pending: collections.deque[tuple[int, int]] = collections.deque()
        self._configured = False

    def _open_backend(self) -> None:
        harvester = _harvester_class()()
        try:
            harvester.add_file(self._cti)
            harvester.update()
            if not harvester.device_info_list:
                raise CameraError(self.name, f"no GenICam device found through {self._cti}")
            key = {"serial_number": self._serial} if self._serial else None
            self._acquirer = harvester.create(key) if key else harvester.create()
        except CameraError:
            harvester.reset()
            raise
        except Exception as err:  # vendor producers raise their own exception types
            harvester.reset()
            raise CameraError(self.name, f"GenICam open failed: {err}") from err
        self._harvester = harvester
        self._pending.clear()
        self._configured = False

    def _configure_backend(self, settings: CameraSettings) -> None:
        nodes = self._acquirer.remote_device.node_map
        needed = [
            *REQUIRED_FEATURES,
            *(["TriggerSoftware"] if settings.trigger == "software" else []),
        ]
        missing = [f for f in needed if not nodes.has_node(f)]
        if missing:
            # Without them the exposure and the trigger instant are the device's, not ours.
            raise CameraError(
                self.name,
                f"the GenICam device lacks the feature(s) {', '.join(missing)} (SFNC) that "
                "inspection needs to set exposure and trigger each frame",
            )
        try:
            if self._acquirer.is_acquiring():
                self._acquirer.stop()
            _set_mono_format(nodes)
            nodes.ExposureTime.value = float(settings.exposure_us)
            nodes.Gain.value = float(settings.gain_db)
            nodes.TriggerMode.value = "On"
            nodes.TriggerSource.value = "Software" if settings.trigger == "software" else "Line1"
            self._acquirer.start()
        except Exception as err:
            raise CameraError(self.name, f"GenICam configure failed: {err}") from err
        self._configured = True

    def _trigger_backend(self, frame_id: int, timestamp_ns: int) -> None:
        if not self._configured:
            raise CameraError(self.name, "configure() a GenICam camera before trigger()")
        if not self._acquirer.is_acquiring():
            self._acquirer.start()
        if self.settings.trigger == "software":
            self._acquirer.remote_device.node_map.TriggerSoftware.execute()
        self._pending.append((frame_id, timestamp_ns))

    def _grab_backend(self, timeout_s: float) -> Frame:
        if not self._pending:
            raise CameraError(self.name, "grab() without a pending trigger")
        frame_id, timestamp_ns = self._pending.popleft()
        try:
            with self._acquirer.fetch(timeout=timeout_s) as buffer:
                image = copy_mono_frame(buffer.payload.components[0])
        except CameraError:
            raise
        except Exception as err:
            raise CameraError(self.name, f"no GenICam frame within {timeout_s} s: {err}") from err
        return Frame(image, self.name, frame_id, timestamp_ns)

    def _close_backend(self) -> None:
        try:
            if self._acquirer is not None:
                if self._acquirer.is_acquiring():
                    self._acquirer.stop()
                self._acquirer.destroy()
        finally:
            if self._harvester is not None:
                self._harvester.reset()
            self._acquirer = self._harvester = None
