"""Robust ellipse fitting to sub-pixel edge points, with a centre covariance from the residuals.

Points are image pixel coordinates (u right, v down, centre of the first pixel = (0, 0)), shape
(N, 2), float. The fit starts from OpenCV's direct least-squares ellipse (Fitzgibbon), rejects
outlier edge points by the median absolute deviation of their geometric distances, refits, and
finishes with a few Gauss-Newton steps on the geometric distances, whose Jacobian also gives the
covariance of the centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from ivmp_core.params import Params


@dataclass(frozen=True)
class Ellipse:
    """An ellipse in image pixels.

    ``angle_rad`` is the direction of the major axis, measured from +u towards +v (clockwise as
    seen on screen), in [0, pi). ``semi_major_px >= semi_minor_px > 0``.
    """

    u_px: float
    v_px: float
    semi_major_px: float
    semi_minor_px: float
    angle_rad: float

    @property
    def centre(self) -> np.ndarray:
        """(2,) float64 centre (u, v) in px."""
        return np.array([self.u_px, self.v_px])

    def scaled(self, factor: float) -> Ellipse:
        """The concentric ellipse with both semi-axes multiplied by ``factor``."""
        return Ellipse(
            self.u_px,
            self.v_px,
            self.semi_major_px * factor,
            self.semi_minor_px * factor,
            self.angle_rad,
        )

    def points(self, t_rad: np.ndarray) -> np.ndarray:
        """Points at parametric angles ``t_rad`` (shape (M,)) -> (M, 2) (u, v) px.

        Increasing t runs from the major axis towards +v: clockwise as seen on screen.
        """
        u, v = self.sample_maps(np.ones(1), np.asarray(t_rad, dtype=np.float64))
        return np.stack([u, v], axis=-1).astype(np.float64)

    def sample_maps(self, scales: np.ndarray, t_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """u and v (float32, shape (len(scales) * len(t_rad),)) of the points at parametric
        angles ``t_rad`` on the concentric ellipses scaled by ``scales``, scale-major order;
        ready for `cv2.remap` as a 1-row map."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        x = (self.semi_major_px * scales)[:, None] * np.cos(t_rad)[None, :]
        y = (self.semi_minor_px * scales)[:, None] * np.sin(t_rad)[None, :]
        u = (self.u_px + c * x - s * y).astype(np.float32).ravel()
        v = (self.v_px + s * x + c * y).astype(np.float32).ravel()
        return u, v

    def local(self, points: np.ndarray) -> np.ndarray:
        """Points (N, 2) px in the ellipse frame (x along the major axis), shape (N, 2) px."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        du = points[:, 0] - self.u_px
        dv = points[:, 1] - self.v_px
        return np.stack([c * du + s * dv, -s * du + c * dv], axis=-1)

    def normalised_radius(self, points: np.ndarray) -> np.ndarray:
        """(N,) ellipse "radius" of each point: 1 on the ellipse, 0 at the centre."""
        xy = self.local(points)
        return np.hypot(xy[:, 0] / self.semi_major_px, xy[:, 1] / self.semi_minor_px)


def ellipse_from_params(p: np.ndarray) -> Ellipse:
    """Ellipse from (u, v, a, b, angle_rad) with any axis order or angle; normalised."""
    u, v, a, b, angle = (float(x) for x in p)
    a, b = abs(a), abs(b)
    if b > a:
        a, b = b, a
        angle += math.pi / 2
    return Ellipse(u, v, a, b, angle % math.pi)


def ellipse_from_box(box: tuple[Sequence[float], Sequence[float], float]) -> Ellipse:
    """Ellipse from an OpenCV RotatedRect ``((cx, cy), (width, height), angle_deg)``."""
    (cx, cy), (w, h), angle_deg = box
    return ellipse_from_params(np.array([cx, cy, w / 2.0, h / 2.0, math.radians(angle_deg)]))


def distances_and_normals(ellipse: Ellipse, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (N,) px of points (N, 2) to the ellipse (> 0 outside), and the unit
    outward normals (N, 2) in (u, v).

    Linearises the normalised radius rho (1 on the ellipse): d = (rho - 1) / |grad rho|, exact
    for a circle and accurate to second order in d for an ellipse.
    """
    c, s = math.cos(ellipse.angle_rad), math.sin(ellipse.angle_rad)
    du = points[:, 0] - ellipse.u_px
    dv = points[:, 1] - ellipse.v_px
    x = c * du + s * dv
    y = -s * du + c * dv
    gx = x / ellipse.semi_major_px**2
    gy = y / ellipse.semi_minor_px**2
    rho = np.maximum(np.sqrt(x * gx + y * gy), 1e-12)
    gnorm = np.maximum(np.hypot(gx, gy), 1e-12)
    d = (rho - 1.0) * rho / gnorm
    nx, ny = gx / gnorm, gy / gnorm
    return d, np.stack([c * nx - s * ny, s * nx + c * ny], axis=-1)


def geometric_distances(ellipse: Ellipse, points: np.ndarray) -> np.ndarray:
    """Signed distance (N,) px of points (N, 2) to the ellipse, > 0 outside; first-order."""
    return distances_and_normals(ellipse, points)[0]


class EllipseFitParams(Params):
    """Robust ellipse fit settings."""

    max_iterations: int = Field(default=3, ge=1)
    outlier_threshold_sigma: float = Field(default=3.0, gt=0)
    """Points farther than this many robust sigmas (1.4826 MAD) from the ellipse are dropped."""
    min_outlier_threshold_px: float = Field(default=0.25, gt=0)
    """...but never closer than this, so a near-perfect fit does not shed good points."""
    gauss_newton_steps: int = Field(default=0, ge=0)
    """Geometric refinement after the algebraic fit (off: it moves centres by < 0.001 px on
    complete contours and costs more than the rest of the fit)."""
    min_points: int = Field(default=8, ge=6)
    coverage_bins: int = Field(default=24, ge=8)
    """Angular bins for the coverage figure (fewer on small ellipses: ~1 per 2 px)."""


@dataclass(frozen=True)
class EllipseFit:
    """Result of `fit_ellipse_robust`.

    ``centre_cov_px2`` is the (2, 2) covariance of (u, v), scaled from the odd low harmonics
    of the residuals (see `_odd_harmonic_variance`), so it includes the correlation of
    neighbouring edge points; ``coverage`` is the fraction of angular bins around the ellipse
    that hold at least one inlier (1 = edge found all the way round).
    """

    ellipse: Ellipse
    inliers: np.ndarray
    residual_rms_px: float
    centre_cov_px2: np.ndarray
    coverage: float
    edge_var_px2: float = 0.0
    """Per-edge-point variance (px^2) that ``centre_cov_px2`` is scaled from: the odd-harmonic
    estimate expressed per point (or the plain residual variance when there are too few points
    for two odd harmonics); ``centre_cov_px2 = edge_var_px2 * centre_cov_unit``."""
    edge_var_dof: float = 0.0
    """Degrees of freedom of ``edge_var_px2`` (2 per odd harmonic, or points - 5)."""
    centre_cov_unit: np.ndarray | None = None
    """(2, 2) centre covariance per unit edge-point variance (px^2 / px^2): the geometry."""

    @property
    def inlier_fraction(self) -> float:
        return float(np.mean(self.inliers)) if self.inliers.size else 0.0


def _fit_direct(points: np.ndarray) -> Ellipse | None:
    box = cv2.fitEllipseDirect(points.astype(np.float32))
    (_, _), (w, h), _ = box
    if not (np.isfinite(w) and np.isfinite(h)) or min(w, h) <= 0:
        return None
    return ellipse_from_box(box)


def _jacobian(p: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d0 = geometric_distances(ellipse_from_params(p), points)
    jac = np.empty((points.shape[0], 5))
    steps = (1e-4, 1e-4, 1e-4, 1e-4, 1e-6)
    for k, h in enumerate(steps):
        q = p.copy()
        q[k] += h
        jac[:, k] = (geometric_distances(_unnormalised(q), points) - d0) / h
    return d0, jac


def _unnormalised(p: np.ndarray) -> Ellipse:
    # Keeps the parameter order fixed during differentiation (no axis swap near a circle).
    return Ellipse(float(p[0]), float(p[1]), float(p[2]), float(p[3]), float(p[4]))


def _coverage(ellipse: Ellipse, points: np.ndarray, max_bins: int) -> float:
    # About one bin per 2 px of perimeter, so that a small ellipse with ~1 edge point per
    # pixel of perimeter can still show full coverage.
    a, b = ellipse.semi_major_px, ellipse.semi_minor_px
    perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))
    bins = int(min(max_bins, max(8, perimeter // 2)))
    xy = ellipse.local(points)
    t = np.arctan2(xy[:, 1] / ellipse.semi_minor_px, xy[:, 0] / ellipse.semi_major_px)
    idx = ((t + math.pi) * (bins / (2 * math.pi))).astype(np.intp) % bins
    return float(np.count_nonzero(np.bincount(idx, minlength=bins))) / bins


def _median(x: np.ndarray) -> float:
    # np.median's generality costs ~20 us per call; this is called a few times per target.
    xs = np.sort(x)
    n = xs.size
    return float(xs[n // 2]) if n % 2 else 0.5 * float(xs[n // 2 - 1] + xs[n // 2])


def fit_ellipse_robust(
    points: np.ndarray, params: EllipseFitParams | None = None
) -> EllipseFit | None:
    """Fit an ellipse to edge points (N, 2) px, robust to outlier points.

    Returns None when fewer than ``params.min_points`` points remain or the fit degenerates.
    """
    params = params or EllipseFitParams()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] < params.min_points:
        return None
    inliers = np.ones(pts.shape[0], dtype=bool)
    ellipse = _fit_direct(pts)
    if ellipse is None:
        return None
    for _ in range(params.max_iterations):
        d = geometric_distances(ellipse, pts)
        d_in = d[inliers]
        scale = 1.4826 * _median(np.abs(d_in - _median(d_in)))
        threshold = max(params.outlier_threshold_sigma * scale, params.min_outlier_threshold_px)
        new_inliers = np.abs(d) <= threshold
        if new_inliers.sum() < params.min_points:
            return None
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
        refit = _fit_direct(pts[inliers])
        if refit is None:
            return None
        ellipse = refit

    inlier_pts = pts[inliers]
    if params.gauss_newton_steps:
        p = np.array(
            [
                ellipse.u_px,
                ellipse.v_px,
                ellipse.semi_major_px,
                ellipse.semi_minor_px,
                ellipse.angle_rad,
            ]
        )
        for _ in range(params.gauss_newton_steps):
            d, jac = _jacobian(p, inlier_pts)
            step, *_ = np.linalg.lstsq(jac, -d, rcond=None)
            if not np.all(np.isfinite(step)):
                break
            p = p + step
        if p[2] <= 0 or p[3] <= 0 or not np.all(np.isfinite(p)):
            return None
        ellipse = ellipse_from_params(p)
    d, normals = distances_and_normals(ellipse, inlier_pts)
    dof = max(inlier_pts.shape[0] - 5, 1)
    s2 = float(d @ d) / dof
    # Centre block of the geometric-fit normal matrix: d(distance)/d(centre) = -normal. The
    # coupling with the shape parameters vanishes for points all round the ellipse.
    suu = float(normals[:, 0] @ normals[:, 0])
    svv = float(normals[:, 1] @ normals[:, 1])
    suv = float(normals[:, 0] @ normals[:, 1])
    det = suu * svv - suv * suv
    if det <= 1e-9:
        return None
    n_pts = inlier_pts.shape[0]
    low, n_odd = _odd_harmonic_variance(ellipse, inlier_pts, d)
    # Per-point variance that reproduces the centre variance: for a circle with N points,
    # var(centre) = s2 * 2 / N, so s2_equivalent = low * N / 2.
    s2_centre = low * n_pts / 2.0 if low is not None else s2
    unit = np.array([[svv, -suv], [-suv, suu]]) / det
    return EllipseFit(
        ellipse=ellipse,
        inliers=inliers,
        residual_rms_px=math.sqrt(s2),
        centre_cov_px2=s2_centre * unit,
        coverage=_coverage(ellipse, inlier_pts, params.coverage_bins),
        edge_var_px2=s2_centre,
        edge_var_dof=float(2 * n_odd if low is not None else dof),
        centre_cov_unit=unit,
    )


def _odd_harmonic_variance(
    ellipse: Ellipse, points: np.ndarray, d: np.ndarray
) -> tuple[float | None, int]:
    """Centre variance (px^2, per axis) predicted from the odd harmonics 3, 5, 7, ... of the
    residuals around the ellipse, and how many odd harmonics it averages; (None, 0) when
    there are too few points for two of them.

    The centre is the first harmonic of the radial residual. Noise, correlated along the edge
    by blur and the gradient filter, puts about the same power into every low harmonic, so
    harmonics 3, 5, ... measure how much lands in the first. Odd ones only: errors that are
    point-symmetric about the centre (edge bias that depends on the edge's direction relative
    to the pixel grid, blur shrinking the contour) have only even harmonics and cannot move
    the centre, yet they dominate the plain residual RMS on clean images.
    """
    n = points.shape[0]
    k_max = min(9, (n - 1) // 4)
    odd = [k for k in range(3, k_max + 1, 2)]
    if len(odd) < 2:
        return None, 0
    xy = ellipse.local(points)
    t = np.arctan2(xy[:, 1] / ellipse.semi_minor_px, xy[:, 0] / ellipse.semi_major_px)
    ks = np.arange(1, k_max + 1)
    kt = t[:, None] * ks[None, :]
    design = np.concatenate([np.ones((n, 1)), np.cos(kt), np.sin(kt)], axis=1)
    # Normal equations: harmonics up to 9 of points all round the ellipse are well
    # conditioned, and this is several times cheaper than an SVD (it runs for every dot).
    try:
        coef = np.linalg.solve(design.T @ design, design.T @ d)
    except np.linalg.LinAlgError:
        coef, *_ = np.linalg.lstsq(design, d, rcond=None)
    idx = np.array(odd) - 1
    a = coef[1 + idx]
    b = coef[1 + k_max + idx]
    return float(np.mean(a * a + b * b) / 2.0), len(odd)
