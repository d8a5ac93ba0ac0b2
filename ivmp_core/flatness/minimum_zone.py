"""Exact minimum-zone flatness (ISO 12781): the narrowest slab of two parallel planes.

The minimum width of a point set is that of its convex hull, and it is attained at an antipodal
pair of hull features: a facet and the vertex farthest from it, or two edges whose supporting
planes are parallel (Houle & Toussaint 1988). Facets alone are not enough; on saddle-like panels
they overestimate by several per cent.

How the pairs are enumerated (all work in the LSQ plane frame, where a flat surface has small z):

* The hull is qhull's, built in `convex_hull` (on coordinates rescaled to a unit box).
* Facet-vertex pairs: for each facet, the antipodal vertex is the one with the smallest projection
  on its normal. Only vertices whose normal cone can contain the opposite direction are searched
  (lower-side vertices for upward facets and vice versa).
* Edge-edge pairs, via the Gauss map: the normals of the planes supporting edge e (between facets
  a and b) form the great-circle arc n(t) ~ (1 - t) N_a + t N_b, t in [0, 1]. Along that arc the
  supporting value on e's side is linear in t, and the opposite support, min_v n(t).v, is the
  lower envelope of the lines (1 - t) N_a.v + t N_b.v. Its breakpoints are exactly the directions
  where the antipodal vertex switches from v to w across the hull edge (v, w): the edge-edge
  pairs. The envelope is traced kinetically for all arcs at once (each step jumps to the line
  with the next crossing; slopes decrease strictly, so it terminates), which needs no Gauss-map
  topology and is immune to qhull's coplanar triangulation. Between breakpoints the contact
  pair is fixed and the width is (p - v).n, a linear function on a great-circle arc, which has
  no interior minimum where it is positive: the minimum is at a facet normal or a breakpoint.
* Because width(n) = width(-n), only arcs touching the upper hemisphere are traced.

Cost: O(F h) for facets and O(E h) per envelope step, with h hull vertices; for measured or
noisy panels h is a few hundred even at 1e6 points. A surface with no noise at all whose every
point is a hull vertex (an exact paraboloid) makes qhull itself the bottleneck.

The cross-check is a Chebyshev LP (HiGHS) on the hull vertices minimising the vertical width,
re-solved in the frame of its own normal until the normal is stable. The vertical width along
a tilted normal is the Euclidean width times sqrt(1 + slope^2), never less, and equal at zero
slope; so in a frame whose z is the true normal the LP's optimum is the exact zone, and each
re-solve shrinks the error to second order in the remaining tilt.

The exact algorithm (hull, antipodal pairs, the certificate of optimality) is one proof-carrying
computation of ~420 lines; its pieces are not used apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog

from ivmp_core.errors import InputError
from ivmp_core.flatness.convex_hull import ConvexHullFrame, IntArray, convex_hull_frame
from ivmp_core.flatness.plane_fit import (
    FloatArray,
    PlaneFit,
    fit_plane,
    orient_normal,
    to_plane_frame,
)

ContactKind = Literal["facet-vertex", "edge-edge", "coplanar"]

# Below this LSQ peak-to-valley (mm, and relative to the coordinate magnitude: rounding of the
# input itself) the set is treated as coplanar: the exact zone lies between 0 and the LSQ figure,
# so returning the LSQ plane is exact to better than the 1e-9 mm LP tolerance.
COPLANAR_MM = 1e-12
COPLANAR_REL = 1e-14
# Work arrays of the vectorised searches are cut into blocks of about this many elements.
_BLOCK = 1_000_000
# A facet is "upward" when its normal's z exceeds -_SIDE_TOL; erring wide only costs time.
_SIDE_TOL = 1e-9


@dataclass(frozen=True)
class MinimumZone:
    """The exact minimum zone of a point set.

    Attributes:
        flatness_mm: distance between the two enclosing parallel planes, mm.
        normal: (3,) float64 unit normal of the planes, input frame, oriented to the LSQ normal's
            side (+z hemisphere for a face-up surface).
        upper_mm, lower_mm: positions of the two planes along `normal` (normal . p), mm, input
            frame; upper - lower == flatness_mm.
        contact_upper, contact_lower: input indices of the certificate points on each plane
            (3 + 1, 1 + 3 or 2 + 2; empty for a coplanar set).
        kind: which antipodal pair is the minimum.
        hull_vertices: (h,) intp: input indices of the convex hull's vertices (all points when
            the set is coplanar).
        n_candidates: number of antipodal pairs examined.
    """

    flatness_mm: float
    normal: FloatArray
    upper_mm: float
    lower_mm: float
    contact_upper: tuple[int, ...]
    contact_lower: tuple[int, ...]
    kind: ContactKind
    hull_vertices: IntArray
    n_candidates: int


@dataclass(frozen=True)
class LpZone:
    """Result of the Chebyshev-LP cross-check.

    Attributes:
        flatness_mm: width of the points along `normal`, mm.
        normal: (3,) float64 unit normal, input frame, same orientation rule as MinimumZone.
        iterations: LP solves performed (each in the frame of the previous normal).
    """

    flatness_mm: float
    normal: FloatArray
    iterations: int


def _min_projection(directions: FloatArray, points: FloatArray) -> tuple[FloatArray, IntArray]:
    """Per direction, the smallest projection of `points` and the index achieving it."""
    values = np.empty(len(directions))
    index = np.empty(len(directions), dtype=np.intp)
    step = max(1, _BLOCK // max(1, len(points)))
    for start in range(0, len(directions), step):
        block = directions[start : start + step] @ points.T
        index[start : start + step] = block.argmin(axis=1)
        values[start : start + step] = block[np.arange(len(block)), index[start : start + step]]
    return values, index


def _side_vertex_sets(hull: ConvexHullFrame) -> tuple[IntArray, IntArray]:
    """Input indices of hull vertices that touch an upward / a downward facet."""
    nz = hull.normals[:, 2]
    upper = np.unique(hull.simplices[nz >= -_SIDE_TOL])
    lower = np.unique(hull.simplices[nz <= _SIDE_TOL])
    return upper, lower


def facet_vertex_pairs(hull: ConvexHullFrame) -> tuple[FloatArray, IntArray]:
    """Width along every facet normal and the input index of the antipodal vertex.

    Returns:
        widths_mm: (F,) float64, mm; antipodes: (F,) intp input indices.
    """
    upper, lower = _side_vertex_sets(hull)
    widths = np.empty(len(hull.normals))
    antipodes = np.empty(len(hull.normals), dtype=np.intp)
    for facets, side in ((hull.normals[:, 2] >= 0.0, lower), (hull.normals[:, 2] < 0.0, upper)):
        if not facets.any():
            continue
        mins, arg = _min_projection(hull.normals[facets], hull.local_mm[side])
        widths[facets] = hull.offsets_mm[facets] - mins
        antipodes[facets] = side[arg]
    return widths, antipodes


def _hull_edges(hull: ConvexHullFrame) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Each hull edge once: (facet a, facet b, endpoint p, endpoint q), all intp arrays."""
    n_facets = len(hull.simplices)
    facet = np.repeat(np.arange(n_facets), 3)
    opposite = np.tile(np.arange(3), n_facets)
    other = hull.neighbors.ravel()
    keep = facet < other
    facet, opposite, other = facet[keep], opposite[keep], other[keep]
    p = hull.simplices[facet, (opposite + 1) % 3]
    q = hull.simplices[facet, (opposite + 2) % 3]
    return facet, other, p, q


def _envelope_breakpoints(
    na: FloatArray, nb: FloatArray, points: FloatArray
) -> tuple[IntArray, FloatArray, IntArray, IntArray]:
    """Breakpoints of min_v ((1-t) na + t nb) . v over t in [0, 1], for many arcs at once.

    Args:
        na, nb: (m, 3) float64 arc end normals (plane frame).
        points: (k, 3) float64 candidate antipodal vertices (plane frame).
    Returns:
        arc: (r,) intp arc index of each breakpoint; t: (r,) float64 its position;
        before, after: (r,) intp indices into `points` of the antipodes either side of it.
    """
    arcs, ts, befores, afters = [], [], [], []
    step = max(1, _BLOCK // max(1, len(points)))
    for start in range(0, len(na), step):
        alpha = na[start : start + step] @ points.T
        slope = nb[start : start + step] @ points.T - alpha
        m = len(alpha)
        current = alpha.argmin(axis=1)
        t_now = np.zeros(m)
        active = np.arange(m)
        while active.size:
            a, s = alpha[active], slope[active]
            rows = np.arange(active.size)
            a_cur, s_cur = a[rows, current[active]], s[rows, current[active]]
            falling = s_cur[:, None] - s  # > 0: this line ends up below the current one
            with np.errstate(divide="ignore", invalid="ignore"):
                t_cross = (a - a_cur[:, None]) / falling
            # A crossing "behind" t_now is rounding on a line that is already (equally) low.
            t_cross = np.where(falling > 0.0, np.maximum(t_cross, t_now[active][:, None]), np.inf)
            t_next = t_cross.min(axis=1)
            # Several lines through one point: the steepest descender is the envelope after it.
            nxt = np.where(t_cross <= t_next[:, None], s, np.inf).argmin(axis=1)
            going = t_next <= 1.0
            moving = active[going]
            arcs.append(moving + start)
            ts.append(t_next[going])
            befores.append(current[moving])
            afters.append(nxt[going])
            current[moving] = nxt[going]
            t_now[moving] = t_next[going]
            active = moving
    if not arcs:
        empty = np.empty(0, dtype=np.intp)
        return empty, np.empty(0), empty, empty
    return (
        np.concatenate(arcs),
        np.concatenate(ts),
        np.concatenate(befores),
        np.concatenate(afters),
    )


@dataclass(frozen=True)
class _EdgePairs:
    widths_mm: FloatArray
    upper: NDArray[np.intp]  # (r, 2) input indices of the edge on the arc's side
    lower: NDArray[np.intp]  # (r, 2) input indices of the antipodal edge
    normals: FloatArray  # (r, 3) direction n(t), plane frame, unit


def edge_edge_pairs(hull: ConvexHullFrame) -> _EdgePairs:
    """All antipodal edge-edge pairs whose direction lies in the upper hemisphere."""
    fa, fb, p, q = _hull_edges(hull)
    na, nb = hull.normals[fa], hull.normals[fb]
    upper_set, lower_set = _side_vertex_sets(hull)
    # Arcs wholly below the equator are the mirror images of arcs traced from the other side;
    # arcs of zero length (coplanar triangles of one qhull facet) hold only a facet normal.
    touches_up = np.maximum(na[:, 2], nb[:, 2]) >= 0.0
    real = np.abs(na - nb).max(axis=1) > 1e-15
    pieces: list[_EdgePairs] = []
    groups = (
        (touches_up & real & (np.minimum(na[:, 2], nb[:, 2]) >= 0.0), lower_set),
        (touches_up & real & (np.minimum(na[:, 2], nb[:, 2]) < 0.0), hull.vertices),
    )
    for select, side in groups:
        idx = np.flatnonzero(select)
        if idx.size == 0:
            continue
        arc, t, before, after = _envelope_breakpoints(na[idx], nb[idx], hull.local_mm[side])
        e = idx[arc]
        n_t = (1.0 - t)[:, None] * na[e] + t[:, None] * nb[e]
        norm = np.linalg.norm(n_t, axis=1)
        top = (1.0 - t) * hull.offsets_mm[fa[e]] + t * hull.offsets_mm[fb[e]]
        bottom = np.einsum("rj,rj->r", n_t, hull.local_mm[side[before]])
        pieces.append(
            _EdgePairs(
                widths_mm=(top - bottom) / norm,
                upper=np.column_stack([p[e], q[e]]),
                lower=np.column_stack([side[before], side[after]]),
                normals=n_t / norm[:, None],
            )
        )
    if not pieces:
        return _EdgePairs(
            np.empty(0), np.empty((0, 2), np.intp), np.empty((0, 2), np.intp), np.empty((0, 3))
        )
    return _EdgePairs(
        widths_mm=np.concatenate([x.widths_mm for x in pieces]),
        upper=np.concatenate([x.upper for x in pieces]),
        lower=np.concatenate([x.lower for x in pieces]),
        normals=np.concatenate([x.normals for x in pieces]),
    )


def _edge_edge_normal(
    local: FloatArray, upper: IntArray, lower: IntArray, guess: FloatArray
) -> FloatArray:
    """Common normal of two edges (exact cross product), or `guess` when they are parallel."""
    n = np.cross(local[upper[1]] - local[upper[0]], local[lower[1]] - local[lower[0]])
    norm = float(np.linalg.norm(n))
    if norm <= 1e-12 * float(np.linalg.norm(local[upper[1]] - local[upper[0]])) * float(
        np.linalg.norm(local[lower[1]] - local[lower[0]])
    ):
        return guess
    n = n / norm
    return -n if float(n @ guess) < 0.0 else n


def _coplanar_zone(points: FloatArray, fit: PlaneFit) -> MinimumZone:
    proj = points @ fit.normal
    return MinimumZone(
        flatness_mm=float(proj.max() - proj.min()),
        normal=fit.normal,
        upper_mm=float(proj.max()),
        lower_mm=float(proj.min()),
        contact_upper=(),
        contact_lower=(),
        kind="coplanar",
        hull_vertices=np.arange(len(points), dtype=np.intp),
        n_candidates=0,
    )


def minimum_zone(points_mm: FloatArray, fit: PlaneFit | None = None) -> MinimumZone:
    """Exact minimum-zone flatness of a point set.

    Args:
        points_mm: (n, 3) float64, mm, input frame; validated (see flatness.validate_points).
        fit: the LSQ plane of the same points (its plane-frame coordinates are reused);
            computed when None.
    Returns:
        MinimumZone in the input frame.
    """
    points = np.asarray(points_mm, dtype=np.float64)
    fit = fit_plane(points) if fit is None else fit
    local = fit.local_mm if len(fit.local_mm) == len(points) else to_plane_frame(points, fit)
    flat_below = max(COPLANAR_MM, COPLANAR_REL * float(np.abs(points).max()))
    hull = convex_hull_frame(local) if fit.flatness_mm > flat_below else None
    if hull is None:
        if fit.flatness_mm > 1e-9:
            raise InputError("convex hull failed on a point set that is not flat; check the input")
        return _coplanar_zone(points, fit)
    facet_w, antipode = facet_vertex_pairs(hull)
    edges = edge_edge_pairs(hull)
    best_facet = int(np.argmin(facet_w))
    use_edge = edges.widths_mm.size > 0 and float(edges.widths_mm.min()) < facet_w[best_facet]
    if use_edge:
        r = int(np.argmin(edges.widths_mm))
        upper, lower = tuple(edges.upper[r]), tuple(edges.lower[r])
        exact_n = _edge_edge_normal(local, edges.upper[r], edges.lower[r], edges.normals[r])
        # The cross product is the exact common normal, unless ties made (before, after) a pair
        # that is not a hull edge; then the arc's own direction n(t) is the better one.
        v = local[hull.vertices]
        n_local = min((exact_n, edges.normals[r]), key=lambda n: float(np.ptp(v @ n)))
        kind: ContactKind = "edge-edge"
    else:
        upper = tuple(hull.simplices[best_facet])
        lower = (int(antipode[best_facet]),)
        n_local = hull.normals[best_facet]
        kind = "facet-vertex"
    if n_local[2] < 0.0:
        n_local, upper, lower = -n_local, lower, upper
    normal = orient_normal(fit.plane_from_input.T @ n_local, fit.normal)
    # Planes from the points actually used, over the hull (= over all points), in the input frame.
    proj_local = local[hull.vertices] @ n_local
    offset = float(fit.centroid_mm @ normal)
    return MinimumZone(
        flatness_mm=float(proj_local.max() - proj_local.min()),
        normal=normal,
        upper_mm=float(proj_local.max()) + offset,
        lower_mm=float(proj_local.min()) + offset,
        contact_upper=tuple(sorted(int(i) for i in upper)),
        contact_lower=tuple(sorted(int(i) for i in lower)),
        kind=kind,
        hull_vertices=hull.vertices,
        n_candidates=int(len(facet_w) + edges.widths_mm.size),
    )


def _basis_from_normal(normal: FloatArray) -> FloatArray:
    """(3, 3) rotation whose last row is `normal` (unit), rows right-handed."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = np.cross(helper, normal)
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(normal, e1), normal])


def chebyshev_zone(
    points_mm: FloatArray, start_normal: FloatArray, max_iterations: int = 6
) -> LpZone:
    """Minimum zone by a Chebyshev LP (HiGHS), re-solved in the frame of its own normal.

    Each solve minimises the vertical width max|z - a x - b y - c| in a frame whose z axis is the
    previous normal; the Euclidean width along the solution's normal is measured directly.

    Args:
        points_mm: (k, 3) float64, mm, any frame (use the hull vertices: same zone, fewer rows).
        start_normal: (3,) float64 unit vector in that frame (e.g. the LSQ normal).
        max_iterations: LP solves at most.
    Returns:
        LpZone in the frame of `points_mm`, normal oriented to `start_normal`'s side.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    centred = pts - pts.mean(axis=0)
    normal = np.asarray(start_normal, dtype=np.float64) / np.linalg.norm(start_normal)
    best_w = float(np.ptp(centred @ normal))
    best_n = normal
    iterations = 0
    for _ in range(max_iterations):
        rotation = _basis_from_normal(normal)
        w = centred @ rotation.T
        sx, sy = (
            max(float(np.abs(w[:, 0]).max()), 1e-300),
            max(float(np.abs(w[:, 1]).max()), 1e-300),
        )
        x, y, z = w[:, 0] / sx, w[:, 1] / sy, w[:, 2]
        ones = np.ones_like(x)
        # Variables (a, b, c, t): |z - a x - b y - c| <= t, minimise t.
        a_ub = np.block(
            [
                [-x[:, None], -y[:, None], -ones[:, None], -ones[:, None]],
                [x[:, None], y[:, None], ones[:, None], -ones[:, None]],
            ]
        )
        b_ub = np.concatenate([-z, z])
        res = linprog(
            c=[0.0, 0.0, 0.0, 1.0],
            A_ub=a_ub,
            b_ub=b_ub,
            bounds=[(None, None), (None, None), (None, None), (0.0, None)],
            method="highs",
        )
        iterations += 1
        if res.status != 0:
            break
        ga, gb = res.x[0] / sx, res.x[1] / sy
        new = rotation.T @ np.array([-ga, -gb, 1.0])
        new /= np.linalg.norm(new)
        width = float(np.ptp(centred @ new))
        if width < best_w:
            best_w, best_n = width, new
        if float(np.linalg.norm(new - normal)) < 1e-14:
            break
        normal = new
    return LpZone(
        flatness_mm=best_w,
        normal=orient_normal(best_n, np.asarray(start_normal, dtype=np.float64)),
        iterations=iterations,
    )
