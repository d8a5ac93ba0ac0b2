"""The GenICam backend against a real GenTL producer: `viky.cti` of the `genicam` package.

Viky (Machine Vision Games Ltd.) is the GenICam committee's reference producer: three simulated
devices (serials 0, 1, 2) that free-run a bouncing-ball image, 400 x 400, RGBa8 or Mono8. Its
node map has no ExposureTime, Gain, TriggerMode, TriggerSource or TriggerSoftware, so it cannot
be configured or software-triggered; what it serves is tested here: discovery, open by serial,
the refusal naming the missing features, and a real buffer fetched and copied by the same code
that `grab` uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from devices.camera import CameraConfig, CameraError, CameraSettings
from devices.camera_backends import make_camera
from devices.camera_genicam import GenICamCamera, copy_mono_frame

genicam = pytest.importorskip("genicam", reason="the 'genicam' package (dev extra) ships viky.cti")
VIKY = str(Path(genicam.__file__).parent / "viky.cti")


def test_viky_opens_by_serial_and_refuses_configuration_naming_what_it_lacks() -> None:
    cam = make_camera(CameraConfig(backend="genicam", genicam_cti=VIKY, genicam_serial="1"), "main")
    assert isinstance(cam, GenICamCamera)
    with cam:
        assert cam._acquirer.remote_device.node_map.Width.value == 400
        with pytest.raises(CameraError, match="configure\\(\\) a GenICam camera before trigger"):
            cam.trigger()
        with pytest.raises(CameraError) as err:
            cam.configure(CameraSettings(exposure_us=2000.0))
        msg = str(err.value)
        assert "ExposureTime, Gain, TriggerMode, TriggerSource, TriggerSoftware" in msg
        assert "\n" not in msg
    assert not cam.is_open
    with pytest.raises(CameraError, match="no GenICam device|open failed"):
        make_camera(
            CameraConfig(backend="genicam", genicam_cti=VIKY, genicam_serial="99"), "main"
        ).open()


def test_a_real_viky_buffer_is_copied_out_as_a_grey_image() -> None:
    with GenICamCamera(VIKY, "main") as cam:
        acquirer = cam._acquirer
        nodes = acquirer.remote_device.node_map
        nodes.PixelFormat.value = "Mono8"
        acquirer.start()
        with acquirer.fetch(timeout=10.0) as buffer:
            component = buffer.payload.components[0]
            image = copy_mono_frame(component)
            assert image.shape == (400, 400) and image.dtype == np.uint8
            assert np.array_equal(image, component.data.reshape(400, 400))
            assert not np.shares_memory(image, component.data)
        assert image.std() > 0  # a ball on a background, not an empty buffer
        nodes_colour = "RGBa8" in nodes.PixelFormat.symbolics
        acquirer.stop()
        if nodes_colour:
            nodes.PixelFormat.value = "RGBa8"
            acquirer.start()
            with acquirer.fetch(timeout=10.0) as buffer, pytest.raises(CameraError, match="grey"):
                copy_mono_frame(buffer.payload.components[0])
            acquirer.stop()
