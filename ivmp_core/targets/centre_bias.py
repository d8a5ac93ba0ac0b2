"""Perspective bias of circular-target centres, and its correction.

Under central projection a circle images to an ellipse whose centre is *not* the image of the
circle's centre. With the circle's plane basis (e1, e2), centre X0 (camera frame, mm) and radius
R, the homography plane -> pixels is H = K [e1 e2 X0]; the circle's dual conic diag(1, 1, -1/R^2)
maps to H diag(1, 1, -1/R^2) H^T, and the ellipse centre is that dual conic applied to the line
at infinity (0, 0, 1). The projected centre is K X0. Their difference is the bias; subtracting it
from a measured ellipse centre gives the projected centre, which is what the bundle adjustment
models. With the lens's distortion given, `centre_bias_px` takes the area centroid of the
distorted image instead (`distorted_images_px`): distortion's curvature over the target adds
a shift that grows with the target's image size.

For IVMP (f = 24 mm / 5.5 um = 4364 px, 2.5 m standoff, target plane tilted 45 deg to the
optical axis) the bias on the optical axis is 0.009 px for a 10 mm diameter target and 0.035 px
for a 20 mm one (about f (R / D)^2 sin(2 tilt) / 2, growing with the square of the radius); it
vanishes for a plane facing the camera. That is as large as the 0.02 px centring budget, so the
adjustment should correct it once the reconstruction gives the target normals.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import distort


def _plane_bases(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return e1, e2


def _homographies(
    camera_matrix: np.ndarray, centres_cam_mm: np.ndarray, normals_cam: np.ndarray
) -> np.ndarray:
    e1, e2 = _plane_bases(normals_cam)
    basis = np.stack([e1, e2, centres_cam_mm], axis=2)  # (N, 3, 3): columns e1, e2, X0
    return np.einsum("ij,njk->nik", camera_matrix, basis)


def _check(
    camera_matrix: np.ndarray, centres: np.ndarray, normals: np.ndarray, radius_mm: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    k = np.asarray(camera_matrix, dtype=np.float64)
    if k.shape != (3, 3):
        raise InputError(f"camera_matrix must be 3 x 3, got shape {k.shape}")
    x = np.atleast_2d(np.asarray(centres, dtype=np.float64))
    n = np.atleast_2d(np.asarray(normals, dtype=np.float64))
    if x.shape[1:] != (3,) or n.shape != x.shape:
        raise InputError(f"centres and normals must both be (N, 3); got {x.shape} and {n.shape}")
    r = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), (x.shape[0],))
    if np.any(x[:, 2] <= 0):
        raise InputError("a target centre is not in front of the camera (z_mm <= 0)")
    if np.any(np.linalg.norm(n, axis=1) == 0) or np.any(r <= 0):
        raise InputError("target normals must be non-zero and radii positive")
    return k, x, n, r


def ellipse_centres_px(
    camera_matrix: np.ndarray,
    centres_cam_mm: np.ndarray,
    normals_cam: np.ndarray,
    radius_mm: float | np.ndarray,
) -> np.ndarray:
    """Exact image centres (N, 2) px of the ellipses that circles project to.

    Args:
        camera_matrix: (3, 3) pinhole intrinsics K (px).
        centres_cam_mm: (N, 3) circle centres in the camera frame (mm, z forward).
        normals_cam: (N, 3) circle plane normals in the camera frame (any length, either sign).
        radius_mm: circle radius, scalar or (N,).
    """
    k, x, n, r = _check(camera_matrix, centres_cam_mm, normals_cam, radius_mm)
    h = _homographies(k, x, n)
    dual = np.zeros((x.shape[0], 3, 3))
    dual[:, 0, 0] = 1.0
    dual[:, 1, 1] = 1.0
    dual[:, 2, 2] = -1.0 / r**2
    centre_h = np.einsum("nij,njk,nk->ni", h, dual, h[:, 2, :])
    return centre_h[:, :2] / centre_h[:, 2:3]


def ellipse_axes_px(
    camera_matrix: np.ndarray,
    centres_cam_mm: np.ndarray,
    normals_cam: np.ndarray,
    radius_mm: float | np.ndarray,
) -> np.ndarray:
    """Semi-major and semi-minor axes (N, 2) px of the images of circles (arguments as in
    `ellipse_centres_px`); what a target of that size will measure in the image."""
    k, x, n, r = _check(camera_matrix, centres_cam_mm, normals_cam, radius_mm)
    h_inv = np.linalg.inv(_homographies(k, x, n))
    point_conic = np.zeros((x.shape[0], 3, 3))
    point_conic[:, 0, 0] = 1.0
    point_conic[:, 1, 1] = 1.0
    point_conic[:, 2, 2] = -(r**2)
    conic = np.einsum("nji,njk,nkl->nil", h_inv, point_conic, h_inv)
    m = conic[:, :2, :2]
    b = conic[:, :2, 2]
    centre = -np.linalg.solve(m, b[:, :, None])[:, :, 0]
    level = np.einsum("ni,nij,nj->n", centre, m, centre) - conic[:, 2, 2]
    eig = np.linalg.eigvalsh(m)  # ascending: the smaller eigenvalue gives the major axis
    axes = np.sqrt(level[:, None] / eig)
    return axes


def projected_centres_px(camera_matrix: np.ndarray, centres_cam_mm: np.ndarray) -> np.ndarray:
    """Pinhole projections (N, 2) px of points (N, 3) mm in the camera frame."""
    k = np.asarray(camera_matrix, dtype=np.float64)
    x = np.atleast_2d(np.asarray(centres_cam_mm, dtype=np.float64))
    p = x @ k.T
    return p[:, :2] / p[:, 2:3]


def distorted_images_px(
    camera_matrix: np.ndarray,
    dist: np.ndarray | tuple[float, ...],
    centres_cam_mm: np.ndarray,
    normals_cam: np.ndarray,
    radius_mm: float | np.ndarray,
    n_vertices: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """Area centroids (N, 2) px and semi-axes (N, 2) px (major first) of the images of circles
    through a lens with Brown distortion.

    The circle's rim is sampled at ``n_vertices`` points, projected and distorted, and the
    polygon's area moments taken (Green's theorem). The axes are those of the ellipse with the
    same second central moments (a uniform ellipse's are a^2 / 4 and b^2 / 4).

    - Centroid: distortion bends the ellipse; its curvature over the target moves the centroid
      by about ``k1 a^2 x`` (normalised units, a = image radius), 0.005 px towards the centre
      at 3000 px from it for a 50 px dot under IVMP's k1 = -0.045 -- a size-dependent shift a
      calibration with large plate dots would otherwise absorb into its intrinsics and hand to
      the smaller panel targets.
    - Axes: away from the image centre distortion scales a dot by its local derivative: under
      the quick lens (k1 = -0.045) a dot 700 px from the centre images 4-5 % smaller along the
      radius than its pinhole ellipse (`ellipse_axes_px`), which is what an ellipse fit measures.
    """
    k, x, n, r = _check(camera_matrix, centres_cam_mm, normals_cam, radius_mm)
    e1, e2 = _plane_bases(n)
    theta = 2.0 * np.pi * np.arange(n_vertices) / n_vertices
    rim = x[:, None, :] + r[:, None, None] * (
        np.cos(theta)[None, :, None] * e1[:, None, :]
        + np.sin(theta)[None, :, None] * e2[:, None, :]
    )
    xy = distort((rim[..., :2] / rim[..., 2:3]).reshape(-1, 2), dist).reshape(len(x), -1, 2)
    u, v = xy[..., 0] * k[0, 0] + k[0, 2], xy[..., 1] * k[1, 1] + k[1, 2]
    u0, v0 = u.mean(axis=1, keepdims=True), v.mean(axis=1, keepdims=True)
    u, v = u - u0, v - v0  # moments about a nearby origin: no cancellation
    u1, v1 = np.roll(u, -1, axis=1), np.roll(v, -1, axis=1)
    cross = u * v1 - u1 * v
    area = cross.sum(axis=1) / 2.0
    cu = ((u + u1) * cross).sum(axis=1) / (6.0 * area)
    cv = ((v + v1) * cross).sum(axis=1) / (6.0 * area)
    iuu = ((u * u + u * u1 + u1 * u1) * cross).sum(axis=1) / (12.0 * area) - cu * cu
    ivv = ((v * v + v * v1 + v1 * v1) * cross).sum(axis=1) / (12.0 * area) - cv * cv
    iuv = ((u * v1 + 2.0 * u * v + 2.0 * u1 * v1 + u1 * v) * cross).sum(axis=1) / (
        24.0 * area
    ) - cu * cv
    mom = np.stack([np.stack([iuu, iuv], -1), np.stack([iuv, ivv], -1)], -2)
    eig = np.linalg.eigvalsh(mom)[:, ::-1]  # descending: major first
    # An n-gon inscribed in a circle has sqrt((2 + cos(2 pi / n)) / 3) of its equivalent radius
    # (0.9992 for 64 vertices); the affine part of the imaging keeps that ratio.
    inscribed = np.sqrt((2.0 + np.cos(2.0 * np.pi / n_vertices)) / 3.0)
    centroids = np.stack([cu + u0[:, 0], cv + v0[:, 0]], axis=1)
    return centroids, 2.0 * np.sqrt(np.maximum(eig, 0.0)) / inscribed


def blur_corrected_axes_px(
    semi_major_px: np.ndarray, semi_minor_px: np.ndarray, edge_width_px: np.ndarray | None
) -> np.ndarray:
    """Semi-axes (N, 2) px of dots whose edges were fitted on a blurred image, the blur's
    inward shift of a curved edge added back.

    The steepest-gradient contour of a disc blurred by a Gaussian of sigma lies inside its
    outline by sigma^2 / (2 rho), rho the outline's radius of curvature: at the ends of an
    ellipse's major axis rho = b^2 / a, at the ends of its minor axis rho = a^2 / b. So a fit
    measures a - sigma^2 a / (2 b^2) and b - sigma^2 b / (2 a^2): a foreshortened 4 px dot
    with a 2 px edge comes out 5-6 % short along its major axis. sigma is extraction's edge
    width / sqrt(2 pi) (the width of a Gaussian edge, `targets.measurement`). Rows without a
    usable edge width (NaN, <= 0, or a blur as wide as the dot) are returned unchanged.
    """
    a = np.asarray(semi_major_px, dtype=np.float64)
    b = np.asarray(semi_minor_px, dtype=np.float64)
    if edge_width_px is None:
        return np.stack([a, b], axis=1)
    s2 = (np.asarray(edge_width_px, dtype=np.float64) / np.sqrt(2.0 * np.pi)) ** 2
    ok = np.isfinite(s2) & (s2 > 0) & (b > 0) & (s2 < b * b)
    s2 = np.where(ok, s2, 0.0)
    aa, bb = np.where(a > 0, a, 1.0), np.where(b > 0, b, 1.0)
    return np.stack([a + s2 * a / (2.0 * bb * bb), b + s2 * b / (2.0 * aa * aa)], axis=1)


def centre_bias_px(
    camera_matrix: np.ndarray,
    centres_cam_mm: np.ndarray,
    normals_cam: np.ndarray,
    radius_mm: float | np.ndarray,
    dist: np.ndarray | tuple[float, ...] | None = None,
) -> np.ndarray:
    """Bias (N, 2) px of a measured circle centre: its image centre minus the projected centre.

    Without ``dist`` (a pinhole camera) the image centre is the ellipse's centre (exact
    conic, perspective eccentricity only). With ``dist`` (k1, k2, p1, p2, k3: the measured
    centres are distorted pixels) it is the area centroid of the distorted image
    (`distorted_images_px`), which an ellipse fit to the dot's edges follows to within a
    few thousandths of a pixel, and the projected centre is distorted too.
    """
    if dist is None:
        return ellipse_centres_px(camera_matrix, centres_cam_mm, normals_cam, radius_mm) - (
            projected_centres_px(camera_matrix, centres_cam_mm)
        )
    k = np.asarray(camera_matrix, dtype=np.float64)
    d = np.asarray(dist, dtype=np.float64)
    image = distorted_images_px(k, d, centres_cam_mm, normals_cam, radius_mm)[0]
    x = np.atleast_2d(np.asarray(centres_cam_mm, dtype=np.float64))
    centre = distort(x[:, :2] / x[:, 2:3], d) * np.array([k[0, 0], k[1, 1]]) + k[:2, 2]
    return image - centre


def correct_centre_bias(
    uv_px: np.ndarray,
    camera_matrix: np.ndarray,
    centres_cam_mm: np.ndarray,
    normals_cam: np.ndarray,
    radius_mm: float | np.ndarray,
) -> np.ndarray:
    """Measured ellipse centres (N, 2) px -> estimated projected circle centres (N, 2) px.

    The bias depends only on the target's 3-D centre, normal and radius, which the
    reconstruction provides; a normal wrong by ~3 deg leaves 10-30 % of the bias (a few
    thousandths of a pixel for IVMP).
    """
    uv = np.atleast_2d(np.asarray(uv_px, dtype=np.float64))
    bias = centre_bias_px(camera_matrix, centres_cam_mm, normals_cam, radius_mm)
    if uv.shape != bias.shape:
        raise InputError(f"uv_px must be (N, 2) matching the centres; got {uv.shape}")
    return uv - bias
