"""Sub-pixel edge points in a small image patch: Canny edge pixels refined along the gradient.

OpenCV's Canny (non-maximum suppression + hysteresis, on our own Sobel gradients) picks the
edge pixels; each is then moved along its gradient direction to the vertex of the parabola
through the gradient magnitude at -1, 0, +1 px (Devernay's refinement), which brings a blurred
step edge to a few hundredths of a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class EdgePoints:
    """Sub-pixel edge points of a patch, in the patch's pixel coordinates.

    ``points``: (N, 2) float64 (u, v) px, centre of the patch's first pixel = (0, 0).
    ``directions``: (N, 2) float64 unit gradient vectors (pointing from dark to bright).
    ``magnitudes``: (N,) float64 gradient magnitude at the edge pixel (grey levels per px).
    """

    points: np.ndarray
    directions: np.ndarray
    magnitudes: np.ndarray

    def select(self, mask: np.ndarray) -> EdgePoints:
        return EdgePoints(self.points[mask], self.directions[mask], self.magnitudes[mask])

    def offset(self, du: float, dv: float) -> EdgePoints:
        return EdgePoints(self.points + np.array([du, dv]), self.directions, self.magnitudes)


def subpixel_edge_points(
    patch: np.ndarray,
    low_fraction: float = 0.2,
    high_fraction: float = 0.4,
    smoothing_px: float = 0.0,
) -> EdgePoints:
    """Edge points of a float32 patch (H, W), thresholds as fractions of its peak gradient.

    ``smoothing_px``: sigma of a Gaussian applied before differentiation (0 = none); it
    trades edge sharpness for noise and leaves a symmetric target's centre unbiased.
    Pixels within 2 px of the patch border are ignored (their refinement would read outside).
    """
    if smoothing_px > 0:
        patch = cv2.GaussianBlur(patch, (0, 0), smoothing_px)
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3)
    # Not cv2.magnitude: its IPP path rounds differently from call to call (results varied
    # in the last bit between two runs on the same patch); IEEE sqrt is exact and repeatable.
    mag = np.sqrt(gx * gx + gy * gy)
    peak = float(mag.max())
    empty = EdgePoints(np.empty((0, 2)), np.empty((0, 2)), np.empty(0))
    if peak <= 0:
        return empty
    # Canny takes 16-bit derivatives: scale the peak to 2^14 so that nothing overflows.
    scale = 16384.0 / peak
    dx = (gx * scale).astype(np.int16)
    dy = (gy * scale).astype(np.int16)
    edges = cv2.Canny(dx, dy, low_fraction * 16384.0, high_fraction * 16384.0, L2gradient=True)
    edges[:2, :] = 0
    edges[-2:, :] = 0
    edges[:, :2] = 0
    edges[:, -2:] = 0
    vs, us = np.nonzero(edges)
    if us.size == 0:
        return empty
    g = mag[vs, us].astype(np.float64)
    nx = gx[vs, us] / g
    ny = gy[vs, us] / g
    n = us.size
    map_x = np.empty((1, 2 * n), np.float32)
    map_y = np.empty((1, 2 * n), np.float32)
    map_x[0, :n] = us - nx
    map_x[0, n:] = us + nx
    map_y[0, :n] = vs - ny
    map_y[0, n:] = vs + ny
    side = cv2.remap(mag, map_x, map_y, cv2.INTER_LINEAR)[0].astype(np.float64)
    g_minus, g_plus = side[:n], side[n:]
    curvature = g_minus - 2.0 * g + g_plus
    ok = curvature < 0
    delta = np.zeros(n)
    delta[ok] = 0.5 * (g_minus[ok] - g_plus[ok]) / curvature[ok]
    ok &= np.abs(delta) <= 0.6
    points = np.stack([us + delta * nx, vs + delta * ny], axis=-1)[ok]
    directions = np.stack([nx, ny], axis=-1)[ok]
    return EdgePoints(points.astype(np.float64), directions.astype(np.float64), g[ok])
