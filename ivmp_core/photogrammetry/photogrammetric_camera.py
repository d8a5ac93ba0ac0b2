"""The photogrammetric camera model of AICON 3D Studio (also Australis, V-STARS), and AICON `.ior`.

Image coordinates are in mm in the image plane, x right, y up, origin at the sensor centre; the
camera looks along its own -z axis. AICON's sign convention keeps the principal distance ``c``
negative (``c_mm`` = -28.785 for a 28.8 mm lens). The collinearity equations with the corrections::

    k = R^T (X - X0)                        (R: omega-phi-kappa, ``rotation_from_angles``)
    xs = c * kx / kz,  ys = c * ky / kz      (reduced to the principal point)
    x  = xh + xs + dx(xs, ys),  y = yh + ys + dy(xs, ys)

    r2 = xs^2 + ys^2
    dr = A1 (r2 - r0^2) + A2 (r2^2 - r0^4) + A3 (r2^3 - r0^6)         radial, zero at r0
    dx = xs dr + B1 (r2 + 2 xs^2) + 2 B2 xs ys + C1 xs + C2 ys          decentering, affinity/shear
    dy = ys dr + B2 (r2 + 2 ys^2) + 2 B1 xs ys

The corrections are AICON's (correct a measured point by subtracting them), but evaluated at the
reduced *projected* coordinates. This was measured, not assumed: with AICON's own adjusted
orientations, points and camera of the JAICOV example, this form reproduces the residuals AICON
wrote into its `.phc` to 0.9 nm RMS; evaluating the corrections at the measured coordinates
instead differs from them by 0.3 um RMS (AICON's residuals are 0.4 um).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ivmp_core.errors import InputError

# Order of the interior parameters in `PhotogrammetricCamera.values` and in the Jacobians.
INTERIOR_NAMES = ("c", "xh", "yh", "a1", "a2", "a3", "b1", "b2", "c1", "c2")
# What AICON adjusted in the JAICOV example (A3, C1, C2 fixed); a `.ior` does not say.
DEFAULT_FREE = ("c", "xh", "yh", "a1", "a2", "b1", "b2")


@dataclass(frozen=True)
class PhotogrammetricCamera:
    """One camera: interior orientation and corrections (mm, AICON units), sensor, and which are free.

    ``values``: (10,) float64 in `INTERIOR_NAMES` order (c_mm < 0, xh_mm, yh_mm, A1 mm^-2,
    A2 mm^-4, A3 mm^-6, B1 mm^-1, B2 mm^-1, C1, C2 dimensionless). ``r0_mm``: the radius where
    the radial correction is zero. ``free``: names of the adjusted parameters.
    """

    camera_id: int
    values: np.ndarray
    r0_mm: float
    sensor_width_mm: float
    sensor_height_mm: float
    width_px: int
    height_px: int
    free: tuple[str, ...] = DEFAULT_FREE
    internal: int = -999

    def value(self, name: str) -> float:
        return float(self.values[INTERIOR_NAMES.index(name)])

    def free_indices(self) -> np.ndarray:
        """(k,) int indices into `values` of the free parameters, in `INTERIOR_NAMES` order."""
        return np.array([i for i, n in enumerate(INTERIOR_NAMES) if n in self.free], dtype=int)

    def with_values(self, values: np.ndarray) -> PhotogrammetricCamera:
        return replace(self, values=np.asarray(values, dtype=float).copy())

    def with_free(self, free: tuple[str, ...]) -> PhotogrammetricCamera:
        unknown = [n for n in free if n not in INTERIOR_NAMES]
        if unknown:
            raise InputError(f"unknown interior parameter(s) {unknown}; known: {INTERIOR_NAMES}")
        return replace(self, free=tuple(n for n in INTERIOR_NAMES if n in free))

    def pixel_mm(self) -> float:
        return self.sensor_width_mm / self.width_px


@dataclass(frozen=True)
class Projection:
    """Projected image coordinates and their Jacobians for n observations.

    ``xy_mm``: (n, 2). ``d_point``: (n, 2, 3) by object point (X, Y, Z mm). ``d_pose``: (n, 2, 6)
    by (X0, Y0, Z0 mm, omega, phi, kappa rad). ``d_interior``: (n, 2, 10) by `INTERIOR_NAMES`.
    ``depth``: (n,) -kz in mm, positive for points in front of the camera.
    """

    xy_mm: np.ndarray
    d_point: np.ndarray
    d_pose: np.ndarray
    d_interior: np.ndarray
    depth: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _axis_rotations(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(m, 3) omega, phi, kappa rad -> three (m, 3, 3) elementary rotations."""
    om, ph, ka = angles[:, 0], angles[:, 1], angles[:, 2]
    m = len(angles)
    r_om = np.zeros((m, 3, 3))
    r_ph = np.zeros((m, 3, 3))
    r_ka = np.zeros((m, 3, 3))
    r_om[:, 0, 0] = 1.0
    r_om[:, 1, 1] = r_om[:, 2, 2] = np.cos(om)
    r_om[:, 1, 2] = -np.sin(om)
    r_om[:, 2, 1] = np.sin(om)
    r_ph[:, 1, 1] = 1.0
    r_ph[:, 0, 0] = r_ph[:, 2, 2] = np.cos(ph)
    r_ph[:, 0, 2] = np.sin(ph)
    r_ph[:, 2, 0] = -np.sin(ph)
    r_ka[:, 2, 2] = 1.0
    r_ka[:, 0, 0] = r_ka[:, 1, 1] = np.cos(ka)
    r_ka[:, 0, 1] = -np.sin(ka)
    r_ka[:, 1, 0] = np.sin(ka)
    return r_om, r_ph, r_ka


_GENERATORS = np.array(
    [
        [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
        [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
        [[0, -1, 0], [1, 0, 0], [0, 0, 0]],
    ],
    dtype=float,
)


def rotation_from_angles(angles: np.ndarray) -> np.ndarray:
    """(m, 3) omega, phi, kappa rad -> (m, 3, 3) R = R_omega R_phi R_kappa (camera axes in world)."""
    r_om, r_ph, r_ka = _axis_rotations(np.atleast_2d(angles))
    return r_om @ r_ph @ r_ka


def rotation_derivatives(angles: np.ndarray) -> np.ndarray:
    """(m, 3) angles -> (m, 3, 3, 3): dR/d(omega, phi, kappa) stacked on axis 1."""
    r_om, r_ph, r_ka = _axis_rotations(np.atleast_2d(angles))
    g = _GENERATORS
    d_om = g[0] @ r_om @ r_ph @ r_ka
    d_ph = r_om @ g[1] @ r_ph @ r_ka
    d_ka = r_om @ r_ph @ g[2] @ r_ka
    return np.stack([d_om, d_ph, d_ka], axis=1)


def angles_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """(m, 3, 3) R -> (m, 3) omega, phi, kappa rad (inverse of `rotation_from_angles`)."""
    r = np.atleast_3d(rotation).reshape(-1, 3, 3)
    phi = np.arcsin(np.clip(r[:, 0, 2], -1.0, 1.0))
    omega = np.arctan2(-r[:, 1, 2], r[:, 2, 2])
    kappa = np.arctan2(-r[:, 0, 1], r[:, 0, 0])
    return np.stack([omega, phi, kappa], axis=1)


def corrections(camera: PhotogrammetricCamera, xs: np.ndarray, ys: np.ndarray) -> tuple:
    """AICON's corrections at reduced coordinates (n,) mm.

    Returns (dx, dy, d_dxs, d_dys, d_params): the corrections (n,) mm, their derivatives by xs
    and ys as (n, 2) [d(dx), d(dy)], and by the interior values as (n, 2, 10).
    """
    _, _, _, a1, a2, a3, b1, b2, c1, c2 = camera.values
    r0s = camera.r0_mm**2
    r2 = xs * xs + ys * ys
    t1, t2, t3 = r2 - r0s, r2**2 - r0s**2, r2**3 - r0s**3
    dr = a1 * t1 + a2 * t2 + a3 * t3
    ddr = a1 + 2.0 * a2 * r2 + 3.0 * a3 * r2 * r2  # d(dr)/d(r2)
    dx = xs * dr + b1 * (r2 + 2 * xs * xs) + 2 * b2 * xs * ys + c1 * xs + c2 * ys
    dy = ys * dr + b2 * (r2 + 2 * ys * ys) + 2 * b1 * xs * ys
    d_dxs = np.stack(
        [
            dr + 2 * xs * xs * ddr + 6 * b1 * xs + 2 * b2 * ys + c1,
            2 * xs * ys * ddr + 2 * b2 * xs + 2 * b1 * ys,
        ],
        axis=1,
    )
    d_dys = np.stack(
        [
            2 * xs * ys * ddr + 2 * b1 * ys + 2 * b2 * xs + c2,
            dr + 2 * ys * ys * ddr + 6 * b2 * ys + 2 * b1 * xs,
        ],
        axis=1,
    )
    n = len(xs)
    d_params = np.zeros((n, 2, 10))
    d_params[:, 0, 3], d_params[:, 1, 3] = xs * t1, ys * t1
    d_params[:, 0, 4], d_params[:, 1, 4] = xs * t2, ys * t2
    d_params[:, 0, 5], d_params[:, 1, 5] = xs * t3, ys * t3
    d_params[:, 0, 6], d_params[:, 1, 6] = r2 + 2 * xs * xs, 2 * xs * ys
    d_params[:, 0, 7], d_params[:, 1, 7] = 2 * xs * ys, r2 + 2 * ys * ys
    d_params[:, 0, 8] = xs
    d_params[:, 0, 9] = ys
    return dx, dy, d_dxs, d_dys, d_params


def project(
    camera: PhotogrammetricCamera,
    poses: np.ndarray,
    points: np.ndarray,
) -> Projection:
    """Project n object points through their images' poses, with analytic Jacobians.

    ``poses``: (n, 6) per observation (X0, Y0, Z0 mm, omega, phi, kappa rad); ``points``: (n, 3)
    object coordinates in mm. Returns a `Projection`.
    """
    rot = rotation_from_angles(poses[:, 3:])
    d_rot = rotation_derivatives(poses[:, 3:])
    d = points - poses[:, :3]
    k = np.einsum("nji,nj->ni", rot, d)  # R^T d
    c = camera.value("c")
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    xs, ys = c * kx / kz, c * ky / kz
    # d(xs, ys)/dk: (n, 2, 3)
    dxy_dk = np.zeros((len(k), 2, 3))
    dxy_dk[:, 0, 0] = c / kz
    dxy_dk[:, 0, 2] = -xs / kz
    dxy_dk[:, 1, 1] = c / kz
    dxy_dk[:, 1, 2] = -ys / kz
    dx, dy, d_dxs, d_dys, d_params = corrections(camera, xs, ys)
    # total derivative of (x, y) by (xs, ys): identity + correction derivatives
    chain = np.empty((len(k), 2, 2))
    chain[:, :, 0] = d_dxs
    chain[:, :, 1] = d_dys
    chain[:, 0, 0] += 1.0
    chain[:, 1, 1] += 1.0
    dxy_dk_total = chain @ dxy_dk
    d_point = dxy_dk_total @ rot.transpose(0, 2, 1)  # dk/dX = R^T
    dk_dang = np.einsum("naji,nj->nia", d_rot, d)  # (n, 3, 3): dk_i/dangle_a
    d_pose = np.concatenate([-d_point, dxy_dk_total @ dk_dang], axis=2)
    d_interior = d_params.copy()
    d_interior[:, :, 0] += np.einsum("nij,nj->ni", chain, np.stack([kx / kz, ky / kz], axis=1))
    d_interior[:, 0, 1] = 1.0
    d_interior[:, 1, 2] = 1.0
    xy = np.stack([camera.value("xh") + xs + dx, camera.value("yh") + ys + dy], axis=1)
    return Projection(xy, d_point, d_pose, d_interior, -kz)


def reduced_from_measured(
    camera: PhotogrammetricCamera, xy_mm: np.ndarray, iterations: int = 8
) -> np.ndarray:
    """Measured (n, 2) mm -> corrected reduced coordinates (xs, ys) mm (fixed-point inversion).

    The inverse of ``x = xh + xs + dx(xs, ys)``; converges in a few steps for lens distortion of
    a few 0.1 mm. Used to start orientation from measured points.
    """
    meas = np.asarray(xy_mm, dtype=float) - [camera.value("xh"), camera.value("yh")]
    red = meas.copy()
    for _ in range(iterations):
        dx, dy, *_ = corrections(camera, red[:, 0], red[:, 1])
        red = meas - np.stack([dx, dy], axis=1)
    return red


def _numbers(name: str, line_no: int, line: str, count: int) -> list[float]:
    fields = line.split()
    if len(fields) < count:
        raise InputError(f"{name} line {line_no}: expected {count} fields, found {len(fields)}")
    try:
        return [float(f) for f in fields[:count]]
    except ValueError:
        bad = next(f for f in fields[:count] if not _is_number(f))
        raise InputError(f"{name} line {line_no}: non-numeric field {bad!r}") from None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def parse_ior(text: str, name: str = ".ior", free: tuple[str, ...] = DEFAULT_FREE) -> list:
    """AICON `.ior` text -> list of `PhotogrammetricCamera` (one 5-line block per camera).

    Block: ``id internal c xh yh A1 A2 r0`` / ``A3`` / ``B1 B2`` / ``C1 C2`` /
    ``width_mm height_mm width_px height_px``. ``free`` is not in the file (AICON keeps it in the
    project); bad input raises `InputError` naming file, line and problem.
    """
    rows = [
        (i + 1, line)
        for i, line in enumerate(text.splitlines())
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise InputError(f"{name}: no camera (empty file)")
    cameras = []
    for start in range(0, len(rows), 5):
        block = rows[start : start + 5]
        if len(block) < 5:
            raise InputError(
                f"{name} line {block[-1][0]}: truncated camera block ({len(block)} of 5 lines)"
            )
        first = _numbers(name, block[0][0], block[0][1], 8)
        a3 = _numbers(name, block[1][0], block[1][1], 1)[0]
        b1, b2 = _numbers(name, block[2][0], block[2][1], 2)
        c1, c2 = _numbers(name, block[3][0], block[3][1], 2)
        width_mm, height_mm, width_px, height_px = _numbers(name, block[4][0], block[4][1], 4)
        cam_id, internal, c, xh, yh, a1, a2, r0 = first
        if c == 0.0 or width_mm <= 0 or height_mm <= 0 or width_px < 1 or height_px < 1:
            raise InputError(
                f"{name} line {block[0][0]}: principal distance or sensor size is zero"
            )
        values = np.array([c, xh, yh, a1, a2, a3, b1, b2, c1, c2])
        cameras.append(
            PhotogrammetricCamera(
                int(cam_id),
                values,
                r0,
                width_mm,
                height_mm,
                int(width_px),
                int(height_px),
                free,
                int(internal),
            )
        )
    return cameras


def format_ior(cameras: list) -> str:
    """`PhotogrammetricCamera` list -> AICON `.ior` text (the layout `parse_ior` reads)."""
    out = []
    for cam in cameras:
        c, xh, yh, a1, a2, a3, b1, b2, c1, c2 = cam.values
        pad = " " * 47
        out.append(
            f"{cam.camera_id:8d} {cam.internal:8d} {c:13.8f} {xh:12.8f} {yh:12.8f} "
            f"{a1:.8e} {a2:.8e} {cam.r0_mm:10.5f}"
        )
        out.append(f"{pad}{a3:.8e}")
        out.append(f"{pad}{b1:.8e} {b2:.8e}")
        out.append(f"{pad}{c1:.8e} {c2:.8e}")
        out.append(
            f"{pad}{cam.sensor_width_mm:10.5f} {cam.sensor_height_mm:10.5f} {cam.width_px:5d} {cam.height_px:5d}"
        )
    return "\n".join(out) + "\n"
