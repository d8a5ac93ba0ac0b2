"""Pinhole camera with Brown distortion (OpenCV's parameterisation) and the binocular rig.

Distortion uses OpenCV's five coefficients ``(k1, k2, p1, p2, k3)`` on normalised image
coordinates ``(x, y) = (X/Z, Y/Z)`` of the camera frame (x right, y down, z forward):

    r2 = x^2 + y^2
    x_d = x (1 + k1 r2 + k2 r2^2 + k3 r2^3) + 2 p1 x y + p2 (r2 + 2 x^2)
    y_d = y (1 + k1 r2 + k2 r2^2 + k3 r2^3) + p1 (r2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy        (px; centre of the top-left pixel is (0, 0))

so ``cv2.calibrateCamera``/``cv2.stereoCalibrate`` results plug in unchanged (K, dist, and
``assistant_from_main`` = their (R, T) with T in mm).

The default sensor is the paper's (Table 1): 6576 x 4384 px of 5.5 um behind a 24 mm lens.
Note that 24 mm on that sensor gives 74.0 x 53.3 deg, a little more than the 72 x 51 deg the
paper quotes; we keep the quoted lens and pixel, which fix the image scale.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from pydantic import Field, model_validator

from ivmp_core.errors import InputError
from ivmp_core.geometry.kinematics import PlatformMount, invert, platform_from_rig, transform
from ivmp_core.params import Params

FULL_WIDTH_PX = 6576
FULL_HEIGHT_PX = 4384
PIXEL_UM = 5.5
FOCAL_MM = 24.0


class CameraIntrinsics(Params):
    """Intrinsics of one camera. Image size in px; focal lengths and principal point in px."""

    width_px: int = Field(default=FULL_WIDTH_PX, gt=0)
    height_px: int = Field(default=FULL_HEIGHT_PX, gt=0)
    fx_px: float = Field(default=FOCAL_MM / PIXEL_UM * 1000.0, gt=0.0)
    fy_px: float = Field(default=FOCAL_MM / PIXEL_UM * 1000.0, gt=0.0)
    cx_px: float = (FULL_WIDTH_PX - 1) / 2.0
    cy_px: float = (FULL_HEIGHT_PX - 1) / 2.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    pixel_um: float = Field(default=PIXEL_UM, gt=0.0)

    @property
    def matrix(self) -> np.ndarray:
        """3x3 float64 camera matrix K (px)."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def focal_mm(self) -> float:
        """Focal length in mm implied by ``fx_px`` and the pixel pitch."""
        return self.fx_px * self.pixel_um / 1000.0

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Full horizontal and vertical field of view of the pinhole (no distortion), deg."""
        return (
            float(np.degrees(2 * np.arctan(self.width_px / 2 / self.fx_px))),
            float(np.degrees(2 * np.arctan(self.height_px / 2 / self.fy_px))),
        )

    @property
    def max_field_r2(self) -> float:
        """Largest undistorted r^2 = x^2 + y^2 where the distortion model is trusted: the
        image corners' plus 25 %. Beyond it a polynomial fitted inside the frame can fold
        far-off points back into the image, so `project` returns NaN there. Cached per set of
        intrinsics (`project` asks for it on every call)."""
        return _max_field_r2(
            self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px, self.dist
        )

    def binned(self, factor: int) -> CameraIntrinsics:
        """The same camera read out with ``factor`` x ``factor`` binning (same field of view).

        Pixel centres move with the convention (centre of the top-left pixel = 0): a full-res
        coordinate c maps to (c + 0.5) / factor - 0.5.
        """
        if factor < 1 or self.width_px % factor or self.height_px % factor:
            raise InputError(
                f"binning factor {factor} must be >= 1 and divide {self.width_px} x {self.height_px}"
            )
        return self.model_copy(
            update={
                "width_px": self.width_px // factor,
                "height_px": self.height_px // factor,
                "fx_px": self.fx_px / factor,
                "fy_px": self.fy_px / factor,
                "cx_px": (self.cx_px + 0.5) / factor - 0.5,
                "cy_px": (self.cy_px + 0.5) / factor - 0.5,
                "pixel_um": self.pixel_um * factor,
            }
        )


@functools.lru_cache(maxsize=64)
def _max_field_r2(
    width_px: int,
    height_px: int,
    fx_px: float,
    fy_px: float,
    cx_px: float,
    cy_px: float,
    dist: tuple[float, float, float, float, float],
) -> float:
    """`CameraIntrinsics.max_field_r2` (a pure function of these numbers, hence the cache)."""
    w, h = width_px - 1.0, height_px - 1.0
    corners = np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])
    xd = (corners - [cx_px, cy_px]) / [fx_px, fy_px]
    return float((undistort(xd, dist) ** 2).sum(axis=1).max() * 1.25**2)


def distort(xy: np.ndarray, dist: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """Apply Brown distortion to normalised coordinates.

    Args:
        xy: (N, 2) float, undistorted normalised coordinates (X/Z, Y/Z).
        dist: (k1, k2, p1, p2, k3).
    Returns:
        (N, 2) float64 distorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    x, y = p[:, 0], p[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort(
    xy_d: np.ndarray, dist: tuple[float, ...] | np.ndarray, iterations: int = 20
) -> np.ndarray:
    """Invert `distort` by Newton iterations (exact to ~1e-14 for realistic lenses).

    Args:
        xy_d: (N, 2) float, distorted normalised coordinates.
        dist: (k1, k2, p1, p2, k3).
    Returns:
        (N, 2) float64 undistorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    target = np.asarray(xy_d, dtype=float).reshape(-1, 2)
    if not any((k1, k2, p1, p2, k3)):
        return target.copy()
    x, y = target[:, 0].copy(), target[:, 1].copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d(radial)/d(r2)
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target[:, 0]
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target[:, 1]
        j11 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        j21 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j21
        dx = (j22 * fx - j12 * fy) / det
        dy = (j11 * fy - j21 * fx) / det
        x -= dx
        y -= dy
        if float(np.max(np.abs(dx) + np.abs(dy), initial=0.0)) < 1e-15:
            break
    return np.stack([x, y], axis=1)


def normalized_to_pixels(xy: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Undistorted normalised (N, 2) -> distorted pixel coordinates (N, 2) px."""
    d = distort(xy, camera.dist)
    return np.stack(
        [camera.fx_px * d[:, 0] + camera.cx_px, camera.fy_px * d[:, 1] + camera.cy_px], 1
    )


def pixels_to_normalized(uv_px: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Distorted pixel coordinates (N, 2) px -> undistorted normalised coordinates (N, 2)."""
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    xd = np.stack(
        [(uv[:, 0] - camera.cx_px) / camera.fx_px, (uv[:, 1] - camera.cy_px) / camera.fy_px], 1
    )
    return undistort(xd, camera.dist)


def undistort_pixels(uv_px: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Distorted pixel coordinates (N, 2) -> ideal (distortion-free) pixel coordinates (N, 2)."""
    xy = pixels_to_normalized(uv_px, camera)
    return np.stack(
        [camera.fx_px * xy[:, 0] + camera.cx_px, camera.fy_px * xy[:, 1] + camera.cy_px], 1
    )


def project(
    points_world: np.ndarray, cam_from_world: np.ndarray, camera: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a camera.

    Args:
        points_world: (N, 3) float mm in the world frame.
        cam_from_world: 4x4 rigid transform.
    Returns:
        uv_px (N, 2) float64 distorted pixel coordinates (NaN behind the camera or outside
        `CameraIntrinsics.max_field_r2`) and depth_mm (N,) float64, the camera-frame Z.
    """
    p = np.asarray(points_world, dtype=float).reshape(-1, 3)
    pc = p @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[:, :2] / z[:, None]
    outside = (z <= 0.0) | ~((xy**2).sum(axis=1) <= camera.max_field_r2)
    xy[outside] = np.nan
    return normalized_to_pixels(xy, camera), z


class Rig(Params):
    """Binocular rig: main camera, assistant camera and ``assistant_from_main`` (R, t_mm).

    ``assistant_from_main`` maps main-camera coordinates to assistant-camera coordinates
    (contract 8), i.e. OpenCV ``stereoCalibrate``'s (R, T) with T in mm.
    """

    main: CameraIntrinsics = CameraIntrinsics()
    assistant: CameraIntrinsics = CameraIntrinsics()
    R: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )
    t_mm: tuple[float, float, float] = (-1000.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _check_rotation(self) -> Rig:
        r = np.asarray(self.R, dtype=float)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("rig R is not a proper rotation matrix")
        return self

    @property
    def assistant_from_main(self) -> np.ndarray:
        """4x4 float64 transform main-camera frame -> assistant-camera frame."""
        return transform(np.asarray(self.R, dtype=float), self.t_mm)

    def cam_from_rig(self, camera: str) -> np.ndarray:
        """4x4 ``cam_from_rig`` for ``camera`` in {'main', 'assistant'} (rig = main frame)."""
        if camera == "main":
            return np.eye(4)
        if camera == "assistant":
            return self.assistant_from_main
        raise InputError(f"unknown camera {camera!r}; expected 'main' or 'assistant'")

    def intrinsics(self, camera: str) -> CameraIntrinsics:
        """Intrinsics of ``camera`` in {'main', 'assistant'}."""
        if camera == "main":
            return self.main
        if camera == "assistant":
            return self.assistant
        raise InputError(f"unknown camera {camera!r}; expected 'main' or 'assistant'")

    def binned(self, factor: int) -> Rig:
        """The rig with both cameras binned by ``factor`` (see `CameraIntrinsics.binned`)."""
        return self.model_copy(
            update={"main": self.main.binned(factor), "assistant": self.assistant.binned(factor)}
        )


CAMERAS = ("main", "assistant")

# A modest, realistic distortion for a 24 mm lens on a full-frame sensor (normalised units).
DEFAULT_MAIN_DIST = (-0.045, 0.012, 2.0e-5, -1.5e-5, 0.0)
DEFAULT_ASSISTANT_DIST = (-0.040, 0.010, -1.0e-5, 2.5e-5, 0.0)


@dataclass(frozen=True)
class RigProfile:
    """A named camera resolution: ``binning`` = 1 for the paper's full 6576 x 4384 px."""

    name: str
    binning: int


PROFILES = {
    "full": RigProfile("full", 1),
    "half": RigProfile("half", 2),
    "quick": RigProfile("quick", 4),
}


def default_rig(profile: str = "full", mount: PlatformMount | None = None) -> Rig:
    """The simulated rig: paper sensor, small distortion, mount-consistent relative pose.

    ``profile``: 'full' (6576 x 4384 px), 'half' (2 x 2 binned, 3288 x 2192 px) or 'quick'
    (4 x 4 binned, 1644 x 1096 px), all with the same field of view. At 'quick' the default
    12 mm dots image at 1-4 px; quick runs that extract targets want larger ones. ``assistant_from_main`` follows the mount: the assistant camera sits at
    the mirror image of the main camera about the platform's x-z plane, toed in by the same
    angle (default baseline 1000 mm, convergence 16 deg).
    """
    if profile not in PROFILES:
        raise InputError(f"unknown camera profile {profile!r}; expected one of {sorted(PROFILES)}")
    mount = mount or PlatformMount()
    main = CameraIntrinsics(dist=DEFAULT_MAIN_DIST)
    assistant = CameraIntrinsics(
        fx_px=main.fx_px * 1.0004,
        fy_px=main.fy_px * 1.0003,
        cx_px=main.cx_px + 6.0,
        cy_px=main.cy_px - 4.0,
        dist=DEFAULT_ASSISTANT_DIST,
    )
    platform_from_main = platform_from_rig(mount)
    ox, oy, oz = mount.rig_offset_mm
    mirrored = mount.model_copy(
        update={"rig_offset_mm": (ox, -oy, oz), "rig_yaw_deg": -mount.rig_yaw_deg}
    )
    platform_from_assistant = platform_from_rig(mirrored)
    a_from_m = invert(platform_from_assistant) @ platform_from_main
    rig = Rig(
        main=main,
        assistant=assistant,
        R=tuple(tuple(float(v) for v in row) for row in a_from_m[:3, :3]),  # type: ignore[arg-type]
        t_mm=tuple(float(v) for v in a_from_m[:3, 3]),  # type: ignore[arg-type]
    )
    return rig.binned(PROFILES[profile].binning)
