"""Least-squares (total least squares) plane, signed distances and the LSQ peak-to-valley.

The least-squares plane is the one that minimises the sum of squared *orthogonal* distances: it
passes through the centroid and its normal is the right singular vector of the centred points with
the smallest singular value. It also defines the "plane frame" in which the minimum-zone search
and DE-PSO work: origin at the centroid, z along the LSQ normal, so that a nearly flat surface has
small z whatever its orientation or its offset in the input frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PlaneFit:
    """A least-squares plane and the signed distances of the points it was fitted to.

    Attributes:
        centroid_mm: (3,) float64, mm, input frame: mean of the points; the plane passes through it.
        normal: (3,) float64 unit vector, input frame; oriented by `orient_normal`.
        plane_from_input: (3, 3) float64 rotation whose rows are (e1, e2, normal): a point p of
            the input frame has plane-frame coordinates `plane_from_input @ (p - centroid_mm)`.
        deviations_mm: (n,) float64, mm: signed distance of each point to the plane, positive on
            the side the normal points to, in input order.
        flatness_mm: peak-to-valley of `deviations_mm` (max - min), mm.
        singular_values_mm: (3,) float64, mm: singular values of the centred points divided by
            sqrt(n) (RMS extents along e1, e2, normal), descending.
        local_mm: (n, 3) float64, mm: the points in the plane frame (what `to_plane_frame`
            returns for them), kept because every later step works there.
    """

    centroid_mm: FloatArray
    normal: FloatArray
    plane_from_input: FloatArray
    deviations_mm: FloatArray
    flatness_mm: float
    singular_values_mm: FloatArray
    local_mm: FloatArray

    @property
    def rms_mm(self) -> float:
        """RMS of the orthogonal residuals about the LSQ plane, mm."""
        return float(self.singular_values_mm[2])


def orient_normal(normal: FloatArray, reference: FloatArray | None = None) -> FloatArray:
    """Return `normal` with a deterministic sign.

    With `reference`, the sign that makes `normal . reference >= 0`; otherwise the sign that puts
    the normal in the +z hemisphere, ties (a vertical plane) broken by +y, then +x.

    Args:
        normal: (3,) float64, any frame.
        reference: (3,) float64 in the same frame, or None.
    Returns:
        (3,) float64, the same line, possibly negated.
    """
    n = np.asarray(normal, dtype=np.float64)
    if reference is not None:
        return -n if float(n @ reference) < 0.0 else n
    for k in (2, 1, 0):
        # A component below 1e-12 is rounding noise on a vertical normal, not a real tilt; letting
        # its sign decide would make the orientation of vertical planes arbitrary.
        if abs(n[k]) > 1e-12:
            return -n if n[k] < 0.0 else n
    return n


def _principal_axes(scatter: FloatArray) -> FloatArray:
    """(3, 3) right-handed rotation whose rows are the principal axes, largest first."""
    _, _, vt = np.linalg.svd(scatter)
    e1, normal = vt[0], vt[2]
    e2 = np.cross(normal, e1)
    e1 = np.cross(e2, normal)
    return np.vstack([e1 / np.linalg.norm(e1), e2 / np.linalg.norm(e2), normal])


def fit_plane(points_mm: FloatArray) -> PlaneFit:
    """Fit the total-least-squares plane to a point set.

    The SVD is taken of the 3x3 scatter matrix of the centred points (its singular vectors are
    the data's own), twice: once in the input frame, then again in the frame of the first
    answer, where the scatter matrix is nearly diagonal and its small entries are formed with
    their own relative precision. One pass alone leaves errors of eps * (largest extent)^2 in
    the matrix, which on a 10 m x 1 mm strip would tilt the normal by ~1e-8 rad. This costs a
    few passes over the data instead of the 300 ms an SVD of a 1e6 x 3 matrix takes. The work
    is done on the transposed (3, n) array, where per-axis reductions are contiguous (5x faster
    than along axis 0 of an (n, 3) array). Centring first keeps 1e4 mm offsets harmless.

    Args:
        points_mm: (n, 3) float64, mm, any frame; n >= 3, already validated.
    Returns:
        PlaneFit in the frame of `points_mm`.
    """
    rows = np.ascontiguousarray(np.asarray(points_mm, dtype=np.float64).T)
    n = rows.shape[1]
    centroid = rows.mean(axis=1)
    centred = rows - centroid[:, None]
    # One correction pass: the mean of 1e6 values near 1e4 carries rounding of ~1e-12 mm.
    correction = centred.mean(axis=1)
    centroid = centroid + correction
    centred -= correction[:, None]
    coarse = _principal_axes(centred @ centred.T)
    local = coarse @ centred
    fine = _principal_axes(local @ local.T)
    rotation = fine @ coarse
    local = fine @ local
    if orient_normal(rotation[2]) @ rotation[2] < 0.0:
        # Keep the frame right-handed: negate the normal and e2 together.
        rotation = rotation * np.array([[1.0], [-1.0], [-1.0]])
        local *= np.array([[1.0], [-1.0], [-1.0]])
    deviations = local[2]
    return PlaneFit(
        centroid_mm=centroid,
        normal=rotation[2],
        plane_from_input=rotation,
        deviations_mm=deviations,
        flatness_mm=float(deviations.max() - deviations.min()),
        singular_values_mm=np.sqrt(np.einsum("ij,ij->i", local, local) / n),
        local_mm=local.T,
    )


def to_plane_frame(points_mm: FloatArray, fit: PlaneFit) -> FloatArray:
    """Express points in the plane frame of `fit`.

    Args:
        points_mm: (n, 3) float64, mm, input frame.
        fit: the plane defining the frame.
    Returns:
        (n, 3) float64, mm, plane frame (origin at the centroid, z along the LSQ normal).
    """
    return (np.asarray(points_mm, dtype=np.float64) - fit.centroid_mm) @ fit.plane_from_input.T


def signed_distances(points_mm: FloatArray, normal: FloatArray, offset_mm: float) -> FloatArray:
    """Signed distances of points to the plane `normal . p = offset_mm`.

    Args:
        points_mm: (n, 3) float64, mm, the frame `normal` is expressed in.
        normal: (3,) float64 unit vector.
        offset_mm: plane position along `normal`, mm.
    Returns:
        (n,) float64, mm, positive on the side `normal` points to.
    """
    return np.asarray(points_mm, dtype=np.float64) @ np.asarray(normal) - offset_mm
