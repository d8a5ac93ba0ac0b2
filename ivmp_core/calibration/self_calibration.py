"""Self-calibration's starting point when there is no calibration campaign.

Two pieces, both pure:

- `initial_intrinsics`: a pinhole camera from the nominal focal length and the sensor (width in
  mm, or pixel pitch and the image's scaling from the sensor's pixels), principal point at the
  image centre, no distortion. The values come from EXIF or, where EXIF lacks them, from config
  keys; the caller says which.
- `relative_pose_from_stations`: the assistant-from-main pose of a rigid pair from its stations.
  Per station the essential matrix of the coded correspondences (same code seen by both
  cameras) gives a rotation and a translation direction (RANSAC, OpenCV); their robust mean
  (rotations: chordal mean with iterative rejection beyond `k` MADs of the angular spread;
  directions: the normalised mean of the kept ones) is the rig's relative pose. The baseline's
  length is not observable from images: it is set to a nominal value and the scale stays
  unknown unless scale bars or known distances fix it.

The adjustment then refines both cameras' intrinsics and the relative pose (rig-constrained
self-calibrating bundle adjustment).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd
from numpy.typing import NDArray
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CameraIntrinsics
from ivmp_core.params import Params

FloatArray = NDArray[np.float64]


class SelfCalibrationParams(Params):
    """`[calibrate.nominal]`: nominal values for a camera whose EXIF lacks them.

    ``focal_length_mm`` and ``sensor_width_mm`` win over EXIF when given (EXIF of these values
    is often absent or rounded); ``pixel_pitch_um`` is the sensor's pixel pitch, with
    ``image_scale`` the image's pixels per sensor pixel (1/3 for a 3x downscaled image).
    ``baseline_mm``: nominal length of the relative pose's translation (the scale is unknown
    without scale bars or distances)."""

    focal_length_mm: float | None = Field(default=None, gt=0.0)
    sensor_width_mm: float | None = Field(default=None, gt=0.0)
    pixel_pitch_um: float | None = Field(default=None, gt=0.0)
    image_scale: float = Field(default=1.0, gt=0.0, le=1.0)
    baseline_mm: float = Field(default=1000.0, gt=0.0)
    min_correspondences: int = Field(default=8, ge=5)
    reject_k: float = Field(default=3.0, gt=0.0)
    min_reject_deg: float = Field(default=0.5, gt=0.0)
    first_pass: bool = True
    """Refine the start by one self-calibrating adjustment of a first reconstruction and match
    again with it (`tasks.self_calibration.bootstrapped_rig`): the nominal start has no
    distortion, and targets near the image edges do not match without it."""


def initial_intrinsics(
    width_px: int,
    height_px: int,
    params: SelfCalibrationParams,
    exif_focal_mm: float | None = None,
    exif_sensor_width_mm: float | None = None,
    label: str = "camera",
) -> CameraIntrinsics:
    """A pinhole start for one camera (image size in px; see the module docstring).

    Raises:
        InputError: no focal length (EXIF or `calibrate.nominal.focal_length_mm`), or neither a
            sensor width nor a pixel pitch.
    """
    focal = params.focal_length_mm or exif_focal_mm
    if not focal:
        raise InputError(
            f"{label}: EXIF has no focal length and calibrate.nominal.focal_length_mm is not set"
        )
    width = params.sensor_width_mm or exif_sensor_width_mm
    if width:
        pixel_mm = width / width_px
    elif params.pixel_pitch_um:
        pixel_mm = params.pixel_pitch_um * 1e-3 / params.image_scale
    else:
        raise InputError(
            f"{label}: no sensor size (EXIF) and neither calibrate.nominal.sensor_width_mm nor "
            "calibrate.nominal.pixel_pitch_um is set"
        )
    f_px = focal / pixel_mm
    return CameraIntrinsics(
        width_px=width_px,
        height_px=height_px,
        fx_px=f_px,
        fy_px=f_px,
        cx_px=(width_px - 1) / 2.0,
        cy_px=(height_px - 1) / 2.0,
        pixel_um=pixel_mm * 1000.0,
    )


@dataclass(frozen=True)
class RelativePose:
    """The robust relative pose and what each station said.

    R: (3, 3) assistant_from_main rotation; t_mm: (3,) its translation, scaled to the nominal
    baseline; station_ids: stations with an estimate; angles_deg: (S,) each station's rotation's
    angle from R; direction_deg: (S,) each station's translation direction's angle from t;
    kept: (S,) bool, the stations the mean used; n_inliers: (S,) RANSAC inliers.
    """

    R: FloatArray
    t_mm: FloatArray
    station_ids: tuple[int, ...]
    angles_deg: FloatArray
    direction_deg: FloatArray
    kept: NDArray[np.bool_]
    n_inliers: NDArray[np.int64]


def _normalised(uv: FloatArray, cam: CameraIntrinsics) -> FloatArray:
    dist = np.asarray(cam.dist, dtype=np.float64)
    pts = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), cam.matrix, dist)
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _station_pose(
    uv_main: FloatArray,
    uv_assistant: FloatArray,
    main: CameraIntrinsics,
    assistant: CameraIntrinsics,
) -> tuple[FloatArray, FloatArray, int] | None:
    a, b = _normalised(uv_main, main), _normalised(uv_assistant, assistant)
    threshold = 1.0 / main.fx_px  # about 1 px in normalised units
    e, mask = cv2.findEssentialMat(
        a, b, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold
    )
    if e is None or e.shape != (3, 3):
        return None
    n, r, t, _ = cv2.recoverPose(e, a, b, np.eye(3), mask=mask)
    if n < 5:
        return None
    r64 = np.asarray(r, dtype=np.float64)
    t64 = np.asarray(t, dtype=np.float64).reshape(3)
    return r64, t64 / np.linalg.norm(t64), int(n)


def _rotation_angle_deg(r: FloatArray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _project_rotation(m: FloatArray) -> FloatArray:
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def relative_pose_from_stations(
    stations: dict[int, tuple[FloatArray, FloatArray]],
    main: CameraIntrinsics,
    assistant: CameraIntrinsics,
    params: SelfCalibrationParams,
) -> RelativePose:
    """Robust assistant_from_main from per-station correspondences (see the module docstring).

    Args:
        stations: station id -> (uv_main (n, 2) px, uv_assistant (n, 2) px), rows paired (the
            same target seen by both cameras at that station).
        main, assistant: the cameras' (initial) intrinsics.

    Raises:
        InputError: fewer than two stations give an estimate.
    """
    est: list[tuple[int, FloatArray, FloatArray, int]] = []
    for sid in sorted(stations):
        uv_a, uv_b = stations[sid]
        if len(uv_a) < params.min_correspondences:
            continue
        pose = _station_pose(np.asarray(uv_a), np.asarray(uv_b), main, assistant)
        if pose is not None:
            est.append((sid, *pose))
    if len(est) < 2:
        raise InputError(
            f"self-calibration: only {len(est)} station(s) give a relative pose of the two "
            f"cameras (need 2, each with >= {params.min_correspondences} targets seen by both)"
        )
    rs = np.stack([e[1] for e in est])
    ts = np.stack([e[2] for e in est])
    kept = np.ones(len(est), dtype=bool)
    r_mean = _project_rotation(rs.mean(axis=0))
    for _ in range(5):
        r_mean = _project_rotation(rs[kept].mean(axis=0))
        ang = np.array([_rotation_angle_deg(r_mean.T @ r) for r in rs])
        mad = max(float(np.median(np.abs(ang[kept] - np.median(ang[kept])))), 1e-6)
        # A floor: with few targets per station the spread is a fraction of a degree, and a
        # station a tenth of a degree off is no outlier (a mispaired one is degrees off).
        spread = max(params.reject_k * 1.4826 * mad, params.min_reject_deg)
        new = ang <= np.median(ang[kept]) + spread
        if new.sum() < 2 or np.array_equal(new, kept):
            break
        kept = new
    t_dir = ts[kept].mean(axis=0)
    t_dir /= np.linalg.norm(t_dir)
    ang = np.array([_rotation_angle_deg(r_mean.T @ r) for r in rs])
    dirs = np.degrees(np.arccos(np.clip(ts @ t_dir, -1.0, 1.0)))
    return RelativePose(
        R=r_mean,
        t_mm=t_dir * params.baseline_mm,
        station_ids=tuple(e[0] for e in est),
        angles_deg=ang,
        direction_deg=dirs,
        kept=kept,
        n_inliers=np.array([e[3] for e in est], dtype=np.int64),
    )


def coded_correspondences(
    observations: pd.DataFrame, images: pd.DataFrame
) -> dict[int, tuple[FloatArray, FloatArray]]:
    """Per station, the coded targets seen once by each camera: (uv_main, uv_assistant) px.

    observations: OBSERVATIONS rows (image_id, u_px, v_px, code_id (NA = uncoded));
    images: image_id, station_id, camera. A code read twice in one image is left out."""
    obs = observations[observations["code_id"].notna()][["image_id", "u_px", "v_px", "code_id"]]
    obs = obs.merge(images[["image_id", "station_id", "camera"]], on="image_id")
    once = obs.groupby(["image_id", "code_id"])["u_px"].transform("size") == 1
    obs = obs[once]
    out: dict[int, tuple[FloatArray, FloatArray]] = {}
    for sid_key, grp in obs.groupby("station_id"):
        sid = int(str(sid_key))
        m = grp[grp["camera"] == "main"].set_index("code_id")
        a = grp[grp["camera"] == "assistant"].set_index("code_id")
        common = m.index.intersection(a.index)
        out[sid] = (
            m.loc[common, ["u_px", "v_px"]].to_numpy(dtype=np.float64),
            a.loc[common, ["u_px", "v_px"]].to_numpy(dtype=np.float64),
        )
    return out
