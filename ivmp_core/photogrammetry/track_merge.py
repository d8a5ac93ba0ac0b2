"""Joining the two tracks of one target that matching left apart (issue 18, real photographs).

Matching joins tracks whose points lie within ``merge_distance_mm``; on a self-calibration's
first rig (nominal focal length, no distortion) the two halves of one dot, each triangulated
from its own group of stations, can lie 6-30 mm apart, mostly in depth, which an image barely
sees. The MMVII panel came out with 9 such pairs (247 points for its ~238 targets), each half
with its own, correlated error. Two tracks are one target when their points are within
``split_merge_mm``, they share no image (one target, one observation per image), and their
rays, reprojected from the point triangulated from them all, stay within 3x the residual RMS of
the whole reconstruction (RMS) and within max(2 x the projection tolerance, 6x that RMS) each:
on the panel 1.8-4.7 px RMS and 4.6-8.3 px at most with a whole-reconstruction RMS of 1.5 px,
where two targets 60 mm apart reproject ~100 px apart. Closest pairs first; a coded track keeps its
number, and two coded tracks are never joined.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.rays import Views, reprojection_px, triangulate, world_rays


def merge_split_tracks(
    views: Views,
    rig: Rig,
    cfw: dict[int, np.ndarray],
    rows: np.ndarray,
    target: np.ndarray,
    n_coded: int,
    n_targets: int,
    tol_px: float,
    max_mm: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """``target`` (M,) int64 (the target index in [0, n_targets) of each observation row
    ``rows`` (M,); coded targets are 0..n_coded-1) with split tracks joined and the indices
    renumbered without the joined ones (coded ones unchanged); the map (n_targets,) from each
    old index to its new one; and how many joins were made."""
    target, n_t = target.copy(), n_targets
    centres, dirs = world_rays(views, rows, cfw)
    pts, _ = triangulate(centres, dirs, target, n_t)
    ok = np.flatnonzero(np.isfinite(pts).all(axis=1))
    pairs = cKDTree(pts[ok]).query_pairs(max_mm, output_type="ndarray")
    if len(pairs) == 0:
        return target, np.arange(n_t), 0
    pairs = ok[pairs]
    # The residual scale of this reconstruction (a first rig leaves pixels, not tenths).
    fin = np.isfinite(pts[target]).all(axis=1)
    res0 = reprojection_px(views, rows[fin], pts[target[fin]], rig, cfw)
    rms0 = float(np.sqrt(np.mean((res0**2).sum(axis=1)))) if fin.any() else float("nan")
    max_rms, max_one = 3.0 * rms0, max(2.0 * tol_px, 6.0 * rms0)
    order = np.argsort(np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1))
    joins, into = 0, np.arange(n_t)
    for a, b in pairs[order].tolist():
        a, b = (b, a) if b < a else (a, b)  # a coded index is the smaller: it stays
        if b < n_coded:
            continue
        sa, sb = target == a, target == b
        if not sa.any() or not sb.any():  # one of them already joined elsewhere
            continue
        if np.intersect1d(views.image[rows[sa]], views.image[rows[sb]]).size:
            continue
        sel = sa | sb
        p, _ = triangulate(centres[sel], dirs[sel], np.zeros(int(sel.sum()), np.int64), 1)
        if not np.isfinite(p).all():
            continue
        res = reprojection_px(views, rows[sel], np.repeat(p, int(sel.sum()), axis=0), rig, cfw)
        err = np.linalg.norm(res, axis=1)
        if np.sqrt(np.mean(err**2)) <= max_rms and err.max() <= max_one:
            target[sb] = a
            into[into == b] = a
            joins += 1
    alive = np.flatnonzero(into == np.arange(n_t))  # every target not joined into another
    remap = np.full(n_t, -1, dtype=np.int64)
    remap[alive] = np.arange(len(alive))
    return remap[target], remap[into], joins
