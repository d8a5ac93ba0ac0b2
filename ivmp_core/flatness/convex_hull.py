"""Convex hull of a (nearly flat) point set in its LSQ plane frame.

The hull is qhull's (scipy.spatial.ConvexHull), built on coordinates rescaled to a unit box: a
convex hull is invariant under axis scaling, and a 10 m x 2 mm slab is badly conditioned for
qhull's precision tests. Facet normals are mapped back to mm exactly.

qhull's cost is about linear here (~0.2-0.3 s at 1e6 points). An exact pre-filter in the
manner of Akl & Toussaint (drop points proven inside the hull of a sample, using the concave
upper / convex lower envelopes interpolated on a grid) was tried: it kept 5-13 % of the points
but cost as much as qhull on the full set, so it is not used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

from ivmp_core.flatness.plane_fit import FloatArray

IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class ConvexHullFrame:
    """The convex hull of the points, expressed in the LSQ plane frame.

    Attributes:
        local_mm: (n, 3) float64, mm: all points in the plane frame (see `plane_fit`).
        vertices: (h,) intp: input indices of the hull vertices, ascending.
        simplices: (F, 3) intp: input indices of each triangular facet.
        neighbors: (F, 3) intp: facet opposite each simplex vertex.
        normals: (F, 3) float64 unit outward facet normals, plane frame.
        offsets_mm: (F,) float64, mm: normals . x on the facet (max over the hull).
    """

    local_mm: FloatArray
    vertices: IntArray
    simplices: IntArray
    neighbors: IntArray
    normals: FloatArray
    offsets_mm: FloatArray


def _qhull(points: FloatArray) -> tuple[ConvexHull, FloatArray] | None:
    scale = points.max(axis=0) - points.min(axis=0)
    if not np.all(scale > 0.0):
        return None
    try:
        return ConvexHull(np.ascontiguousarray(points / scale)), scale
    except QhullError:
        return None


def convex_hull_frame(local_mm: FloatArray) -> ConvexHullFrame | None:
    """Convex hull of points given in the plane frame; None when the set is (numerically) flat.

    Args:
        local_mm: (n, 3) float64, mm, plane frame (z along the LSQ normal).
    """
    built = _qhull(local_mm)
    if built is None:
        return None
    hull, scale = built
    # Plane n'.(x / s) + d = 0 in the unit box is (n' / s).x + d = 0 in mm.
    normals = hull.equations[:, :3] / scale
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    simplices = hull.simplices.astype(np.intp)
    offsets = np.einsum("fkj,fj->fk", local_mm[simplices], normals).max(axis=1)
    return ConvexHullFrame(
        local_mm=local_mm,
        vertices=np.sort(hull.vertices.astype(np.intp)),
        simplices=simplices,
        neighbors=hull.neighbors.astype(np.intp),
        normals=normals,
        offsets_mm=offsets,
    )
