"""Our camera model and rig <-> pycolmap's `Camera`, `Rig` and `Rigid3d`.

Two conventions differ and are handled here, nowhere else:

- Pixel centres: ours put the centre of the top-left pixel at (0, 0) (OpenCV); COLMAP puts it at
  (0.5, 0.5). Principal points and every image coordinate handed to pycolmap are shifted by
  `COLMAP_PIXEL_OFFSET_PX`; `to_colmap_pixels` / `from_colmap_pixels` do it for observations.
- Distortion: our five Brown terms (k1, k2, p1, p2, k3, OpenCV order) are COLMAP's FULL_OPENCV
  model with the rational denominator k4 = k5 = k6 = 0 (same formula, same order), so k3 is
  exact. OPENCV has no k3. Self-calibration must keep k4..k6 at zero, which
  `FULL_OPENCV_FIXED_PARAM_IDXS` names; `camera_from_colmap` refuses a camera whose k4..k6 are not.

The rig frame is the main camera's frame (COLMAP's reference sensor); the assistant's
``sensor_from_rig`` is our ``assistant_from_main``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, CameraIntrinsics, Rig
from ivmp_core.geometry.kinematics import transform

COLMAP_PIXEL_OFFSET_PX = 0.5
COLMAP_MODEL = "FULL_OPENCV"
# Indices of k4, k5, k6 in FULL_OPENCV's (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6):
# the rational terms our Brown model does not have.
FULL_OPENCV_FIXED_PARAM_IDXS = (9, 10, 11)
RIG_ID = 1
CAMERA_IDS = {"main": 1, "assistant": 2}
# A rational term this small changes a projection by far less than 1e-9 px.
_RATIONAL_TOL = 1e-12


def to_colmap_pixels(uv_px: np.ndarray) -> np.ndarray:
    """(N, 2) float px, our convention (first pixel centre (0, 0)) -> COLMAP's (0.5, 0.5)."""
    return np.asarray(uv_px, dtype=float).reshape(-1, 2) + COLMAP_PIXEL_OFFSET_PX


def from_colmap_pixels(uv_px: np.ndarray) -> np.ndarray:
    """(N, 2) float px, COLMAP convention -> ours (inverse of `to_colmap_pixels`)."""
    return np.asarray(uv_px, dtype=float).reshape(-1, 2) - COLMAP_PIXEL_OFFSET_PX


def camera_to_colmap(camera: CameraIntrinsics, camera_id: int) -> pycolmap.Camera:
    """A pycolmap FULL_OPENCV camera that projects exactly as `camera` (after the 0.5 px shift)."""
    k1, k2, p1, p2, k3 = (float(c) for c in camera.dist)
    params = [
        camera.fx_px,
        camera.fy_px,
        camera.cx_px + COLMAP_PIXEL_OFFSET_PX,
        camera.cy_px + COLMAP_PIXEL_OFFSET_PX,
        k1,
        k2,
        p1,
        p2,
        k3,
        0.0,
        0.0,
        0.0,
    ]
    return pycolmap.Camera(
        camera_id=int(camera_id),
        model=COLMAP_MODEL,
        width=int(camera.width_px),
        height=int(camera.height_px),
        params=params,
        has_prior_focal_length=True,
    )


def camera_from_colmap(camera: pycolmap.Camera, pixel_um: float) -> CameraIntrinsics:
    """Our intrinsics from a pycolmap camera (e.g. self-calibrated by the bundle adjustment).

    Accepts FULL_OPENCV with k4 = k5 = k6 = 0, OPENCV (k3 = 0) and PINHOLE. ``pixel_um`` is
    not part of a COLMAP camera and is carried over from the calibration.
    Raises InputError for other models or non-zero rational terms (not representable).
    """
    name = camera.model.name
    p = [float(v) for v in camera.params]
    if name == "FULL_OPENCV":
        if any(abs(p[i]) > _RATIONAL_TOL for i in FULL_OPENCV_FIXED_PARAM_IDXS):
            raise InputError(
                f"camera {camera.camera_id}: FULL_OPENCV k4..k6 = {p[9:12]} are not zero; "
                "the Brown model (k1, k2, p1, p2, k3) cannot represent them"
            )
        dist = (p[4], p[5], p[6], p[7], p[8])
    elif name == "OPENCV":
        dist = (p[4], p[5], p[6], p[7], 0.0)
    elif name == "PINHOLE":
        dist = (0.0, 0.0, 0.0, 0.0, 0.0)
    else:
        raise InputError(
            f"camera {camera.camera_id}: model {name} is not a pinhole + Brown model "
            "(expected FULL_OPENCV, OPENCV or PINHOLE)"
        )
    return CameraIntrinsics(
        width_px=int(camera.width),
        height_px=int(camera.height),
        fx_px=p[0],
        fy_px=p[1],
        cx_px=p[2] - COLMAP_PIXEL_OFFSET_PX,
        cy_px=p[3] - COLMAP_PIXEL_OFFSET_PX,
        dist=dist,
        pixel_um=float(pixel_um),
    )


def rigid_to_colmap(b_from_a: np.ndarray) -> pycolmap.Rigid3d:
    """4x4 float64 rigid transform (t in mm) -> pycolmap Rigid3d."""
    m = np.asarray(b_from_a, dtype=float)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(m[:3, :3]), m[:3, 3].copy())


def rigid_from_colmap(b_from_a: pycolmap.Rigid3d) -> np.ndarray:
    """pycolmap Rigid3d -> 4x4 float64 rigid transform (t in mm)."""
    return transform(
        b_from_a.rotation.matrix(), np.asarray(b_from_a.translation, dtype=float).tolist()
    )


def camera_sensor(camera: str) -> pycolmap.sensor_t:
    """The pycolmap sensor id of ``camera`` in {'main', 'assistant'}."""
    return pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=CAMERA_IDS[camera])


@dataclass(frozen=True)
class ColmapRig:
    """Our rig in pycolmap's terms: ``cameras`` by our camera name, ``rig`` with the main camera
    as reference sensor (rig frame = main camera frame) and the assistant at
    ``sensor_from_rig`` = ``assistant_from_main``."""

    cameras: dict[str, pycolmap.Camera]
    rig: pycolmap.Rig


def rig_to_colmap(rig: Rig) -> ColmapRig:
    """pycolmap cameras (ids `CAMERA_IDS`) and Rig (id `RIG_ID`) for ``rig``."""
    cameras = {cam: camera_to_colmap(rig.intrinsics(cam), CAMERA_IDS[cam]) for cam in CAMERAS}
    colmap_rig = pycolmap.Rig(rig_id=RIG_ID)
    colmap_rig.add_ref_sensor(camera_sensor("main"))
    colmap_rig.add_sensor(camera_sensor("assistant"), rigid_to_colmap(rig.assistant_from_main))
    return ColmapRig(cameras=cameras, rig=colmap_rig)


def rig_from_colmap(
    cameras: dict[str, pycolmap.Camera], colmap_rig: pycolmap.Rig, template: Rig
) -> Rig:
    """Our Rig back from pycolmap (after a self-calibrating adjustment): intrinsics from
    ``cameras`` (by our camera name), ``assistant_from_main`` from the rig's assistant sensor;
    the pixel pitch from ``template`` (COLMAP does not store it)."""
    sensor = camera_sensor("assistant")
    if not colmap_rig.is_ref_sensor(camera_sensor("main")) or not colmap_rig.has_sensor(sensor):
        raise InputError("pycolmap rig does not have the main camera as reference sensor")
    a_from_m = colmap_rig.sensor_from_rig(sensor)
    if a_from_m is None:
        raise InputError("pycolmap rig has no pose for the assistant camera")
    m = rigid_from_colmap(a_from_m)
    return Rig(
        main=camera_from_colmap(cameras["main"], template.main.pixel_um),
        assistant=camera_from_colmap(cameras["assistant"], template.assistant.pixel_um),
        R=tuple(tuple(float(v) for v in row) for row in m[:3, :3]),  # type: ignore[arg-type]
        t_mm=tuple(float(v) for v in m[:3, 3]),  # type: ignore[arg-type]
    )
