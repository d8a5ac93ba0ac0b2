"""Exact-area rasterisation of one circular target (dot, code ring, black mask) in a tile.

The tile's pixel-corner lattice carries the *undistorted* normalised image coordinates of the
camera, computed exactly (Newton inversion of the distortion), and a homography maps them to
the target's face plane in mm. A pixel whose whole footprint lies inside one region (dot,
reflective sector, dark ring sector, black mask, outside) takes that region's value; the
footprint test is conservative (the disc through the pixel's four mapped corners, widened by
5 %). A pixel crossed by one circular edge gets its exact area on each side of the edge's
tangent (analytic coverage); only pixels crossed by two edges or a sector edge are
supersampled (``supersample`` x ``supersample`` points, each mapped exactly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TargetShape:
    """Radii in mm on the face plane; ``sectors`` bool (n_bits,) or None for an uncoded dot.

    Sector k covers angles [k, k+1) * 360 / n_bits deg counterclockwise from the face x axis
    (the homography's first coordinate), as in `ivmp_core.targets.codes.ring_sectors`.
    """

    radius_mm: float
    mask_radius_mm: float
    ring_inner_mm: float = 0.0
    ring_outer_mm: float = 0.0
    sectors: np.ndarray | None = None


def _to_face(xy: np.ndarray, face_from_norm: np.ndarray) -> np.ndarray:
    """Apply the homography to (..., 2) normalised coordinates -> (..., 2) face mm."""
    h = face_from_norm
    w = h[2, 0] * xy[..., 0] + h[2, 1] * xy[..., 1] + h[2, 2]
    a = (h[0, 0] * xy[..., 0] + h[0, 1] * xy[..., 1] + h[0, 2]) / w
    b = (h[1, 0] * xy[..., 0] + h[1, 1] * xy[..., 1] + h[1, 2]) / w
    return np.stack([a, b], axis=-1)


def _classify(ab: np.ndarray, shape: TargetShape) -> tuple[np.ndarray, np.ndarray]:
    """(retro, mask) booleans for face points (..., 2)."""
    r2 = ab[..., 0] ** 2 + ab[..., 1] ** 2
    retro = r2 < shape.radius_mm**2
    if shape.sectors is not None:
        n = len(shape.sectors)
        ring = (r2 >= shape.ring_inner_mm**2) & (r2 < shape.ring_outer_mm**2)
        phi = np.arctan2(ab[..., 1], ab[..., 0]) % (2.0 * np.pi)
        k = np.minimum((phi * (n / (2.0 * np.pi))).astype(np.int64), n - 1)
        retro |= ring & shape.sectors[k]
    return retro, r2 < shape.mask_radius_mm**2


def _half_plane_fraction(dist_px: np.ndarray, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """Exact area of the unit pixel on the inner side of a straight edge.

    ``dist_px``: signed distance (px) from the pixel centre to the edge, positive when the
    centre is inside; ``(nx, ny)``: unit edge normal in pixel axes. The edge's offset over the
    pixel, ``a x + b y`` with ``a = max(|nx|, |ny|)`` and ``b = min(...)``, has a trapezoidal
    distribution; the fraction is its CDF at ``dist_px``.
    """
    a = np.maximum(np.abs(nx), np.abs(ny))
    b = np.minimum(np.abs(nx), np.abs(ny))
    h, k = 0.5 * (a + b), 0.5 * (a - b)
    s = dist_px
    with np.errstate(divide="ignore", invalid="ignore"):
        lower = np.where(b > 1e-9, (s + h) ** 2 / (2.0 * a * b), 0.0)
        upper = np.where(b > 1e-9, 1.0 - (h - s) ** 2 / (2.0 * a * b), 1.0)
    middle = 0.5 * b / a + (s + k) / a
    out = np.where(s <= -k, lower, np.where(s >= k, upper, middle))
    return np.clip(np.where(s <= -h, 0.0, np.where(s >= h, 1.0, out)), 0.0, 1.0)


def _curved_edge_fraction(
    dist_px: np.ndarray, nx: np.ndarray, ny: np.ndarray, curvature: np.ndarray
) -> np.ndarray:
    """Area of the unit pixel inside a convex edge of ``curvature`` (1/px) at ``dist_px``.

    To second order the inside is ``a <= d - curvature * b^2 / 2`` (``a`` along the normal,
    ``b`` along the tangent), so the half-plane area loses ``curvature / 6 (b2^3 - b1^3)``
    where ``[b1, b2]`` is the edge's chord through the pixel.
    """
    tx, ty = -ny, nx
    lo = np.full(dist_px.shape, -np.inf)
    hi = np.full(dist_px.shape, np.inf)
    for n_i, t_i in ((nx, tx), (ny, ty)):
        with np.errstate(divide="ignore", invalid="ignore"):
            b_a = (-0.5 - dist_px * n_i) / t_i
            b_b = (0.5 - dist_px * n_i) / t_i
        flat = np.abs(t_i) < 1e-12
        lo = np.where(flat, lo, np.maximum(lo, np.minimum(b_a, b_b)))
        hi = np.where(flat, hi, np.minimum(hi, np.maximum(b_a, b_b)))
    chord = np.where(hi > lo, (hi**3 - lo**3) / 6.0, 0.0)
    chord = np.where(np.isfinite(chord), chord, 0.0)
    return np.clip(_half_plane_fraction(dist_px, nx, ny) - curvature * chord, 0.0, 1.0)


def target_coverage(
    corners_xy: np.ndarray, face_from_norm: np.ndarray, shape: TargetShape, supersample: int
) -> tuple[np.ndarray, np.ndarray]:
    """Area coverage of the reflective parts and of the whole sticker in a tile.

    Pixels crossed by a single circular boundary (and no sector edge) get the area of the pixel
    on each side of the boundary analytically: the exact area cut by its tangent line, through
    the pixel-to-face Jacobian, less the curvature term (second order in the pixel size; what
    is left is third order, ~1e-4 of a pixel for a 3 px radius). Pixels crossed by two
    boundaries or a sector edge are supersampled.

    Args:
        corners_xy: (h + 1, w + 1, 2) float64 undistorted normalised coordinates of the tile's
            pixel corners (corner (i, j) is at pixel coordinates (u0 - 0.5 + j, v0 - 0.5 + i)).
        face_from_norm: 3x3 homography, normalised image coordinates -> face plane (mm).
        shape: the target's radii and code sectors.
        supersample: samples per pixel side for the pixels that need them.
    Returns:
        (retro, sticker): (h, w) float32 fractions of each pixel covered by reflective area and
        by the whole sticker (dot + ring + black mask).
    """
    ab = _to_face(corners_xy, face_from_norm)
    quad = np.stack([ab[:-1, :-1], ab[:-1, 1:], ab[1:, :-1], ab[1:, 1:]], axis=0)
    centre = quad.mean(axis=0)
    rho = np.sqrt(((quad - centre) ** 2).sum(axis=-1)).max(axis=0) * 1.05 + 1e-12
    r = np.sqrt((centre**2).sum(axis=-1))
    radii = [shape.radius_mm, shape.mask_radius_mm]
    if shape.sectors is not None:
        radii += [shape.ring_inner_mm, shape.ring_outer_mm]
    crossing = np.stack([np.abs(r - rad) <= rho for rad in radii])
    n_cross = crossing.sum(axis=0)
    sector_edge = np.zeros(r.shape, dtype=bool)
    if shape.sectors is not None:
        n = len(shape.sectors)
        touches = (r + rho > shape.ring_inner_mm) & (r - rho < shape.ring_outer_mm)
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.arcsin(np.clip(rho / r, 0.0, 1.0))
        phi = np.arctan2(centre[..., 1], centre[..., 0]) % (2.0 * np.pi)
        k0 = np.floor((phi - delta) * (n / (2.0 * np.pi))).astype(np.int64)
        k1 = np.floor((phi + delta) * (n / (2.0 * np.pi))).astype(np.int64)
        change = (k1 - k0 >= 2) | (shape.sectors[k0 % n] != shape.sectors[k1 % n])
        sector_edge = touches & change
    retro, sticker = _classify(centre, shape)
    retro_f = retro.astype(np.float32)
    sticker_f = sticker.astype(np.float32)

    analytic = (n_cross == 1) & ~sector_edge & (r > 2.0 * rho)
    iy, ix = np.nonzero(analytic)
    if len(iy):
        rad = np.asarray(radii)[np.argmax(crossing[:, iy, ix], axis=0)]
        f0 = centre[iy, ix]
        q = quad[:, iy, ix]
        ju = 0.5 * (q[1] - q[0] + q[3] - q[2])  # d(face)/du, mm per px
        jv = 0.5 * (q[2] - q[0] + q[3] - q[1])  # d(face)/dv
        radial = f0 / r[iy, ix, None]
        gu = (ju * radial).sum(axis=1)
        gv = (jv * radial).sum(axis=1)
        gnorm = np.hypot(gu, gv)
        nx, ny = gu / gnorm, gv / gnorm
        # Curvature (1/px) of the circle's image: t^T Hess|f| t / |grad g| along the tangent.
        jt = ju * -ny[:, None] + jv * nx[:, None]
        bend = ((jt**2).sum(axis=1) - ((jt * radial).sum(axis=1)) ** 2) / r[iy, ix]
        frac_in = _curved_edge_fraction((rad - r[iy, ix]) / gnorm, nx, ny, bend / gnorm)
        eps = 1e-6 * rad[:, None]
        in_retro, in_sticker = _classify(radial * (rad[:, None] - eps), shape)
        out_retro, out_sticker = _classify(radial * (rad[:, None] + eps), shape)
        retro_f[iy, ix] = frac_in * in_retro + (1.0 - frac_in) * out_retro
        sticker_f[iy, ix] = frac_in * in_sticker + (1.0 - frac_in) * out_sticker

    iy, ix = np.nonzero(((n_cross > 0) | sector_edge) & ~analytic)
    if len(iy):
        s = (np.arange(supersample) + 0.5) / supersample
        fy, fx = np.meshgrid(s, s, indexing="ij")
        fy, fx = fy.ravel()[None, :, None], fx.ravel()[None, :, None]
        c00 = corners_xy[iy, ix][:, None, :]
        c01 = corners_xy[iy, ix + 1][:, None, :]
        c10 = corners_xy[iy + 1, ix][:, None, :]
        c11 = corners_xy[iy + 1, ix + 1][:, None, :]
        xy = (1 - fy) * ((1 - fx) * c00 + fx * c01) + fy * ((1 - fx) * c10 + fx * c11)
        sub_retro, sub_sticker = _classify(_to_face(xy, face_from_norm), shape)
        retro_f[iy, ix] = sub_retro.mean(axis=1)
        sticker_f[iy, ix] = sub_sticker.mean(axis=1)
    return retro_f, sticker_f
