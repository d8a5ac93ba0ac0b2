"""Registering a station its coded targets cannot place, once the network exists (issue 18).

A hot spot, a hand or a corner of the panel can leave a station with fewer than two known coded
targets in both cameras (too few for `guided_registration`) while it sees many uncoded targets
that the registered stations have already triangulated. Two kinds of first pose:

- resection from the known coded targets it sees in either camera (three or more distinct
  ones: the generalized absolute pose of both cameras on them alone);
- a rigid fit of the station's own stereo points to the known points, without any
  correspondence: its epipolar pairs (ghosts included) triangulated in its rig frame by the
  calibrated pair; triangles of neighbouring stereo points matched by their side lengths (within
  ``guided_match_mm``) to triangles of neighbouring known points; each match's rigid fit scored
  by how many stereo points land on a known point.

Each first pose is verified and refined as in `guided_registration` (every known point matched
by projection: the unique nearest observation within ``guided_search_px``, then within the
projection tolerance, mutual, then RANSAC of both cameras on those correspondences). A verified
pose is kept only when the station's known coded observations agree with it and no other pose,
far from it, is nearly as well supported (a regular grid of dots repeats itself): a wrong
correspondence is worse than a station left out, which keeps its reason.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy.spatial import cKDTree

from ivmp_core.geometry.camera_model import Rig
from ivmp_core.geometry.kinematics import invert
from ivmp_core.photogrammetry.guided_registration import _refine, _stereo_hypotheses
from ivmp_core.photogrammetry.rays import UNCODED, Views, cams_from_world, reprojection_px
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.registration import PoseSolver, Registration, triangulate_codes

_NEIGHBOURS = 6  # each known point's nearest neighbours that form its triangles
_MIN_SIDE_MM = 20.0  # shorter triangle sides fix no rotation
_MAX_FITS = 4000  # triangle matches scored per station (drawn at random beyond that)
_SAMPLE = 48  # stereo points of the coarse score
_RESCORED = 200  # best coarse fits scored on all stereo points
_MIN_SUPPORT = 6  # known points a fit must put stereo points on
_MAX_FIRST_POSES = 6  # best distinct fits handed to the verification
_RIVAL_RATIO = 0.8  # a distinct pose with this share of the best support: ambiguous
_DISTINCT_MM = 10.0  # camera centres further apart: another pose
_DISTINCT_DEG = 0.5


def _triangles(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of each point with pairs of its k nearest neighbours: vertices (T, 3) int64
    ordered so that their opposite sides ascend, and those sides (T, 3) mm."""
    if len(points) < 3:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3))
    _, nn = cKDTree(points).query(points, k=min(k + 1, len(points)))
    tri = np.array(
        sorted(
            {
                tuple(sorted((i, a, b)))
                for i in range(len(points))
                for a, b in combinations(nn[i, 1:], 2)
            }
        ),
        dtype=np.int64,
    )
    p = points[tri]
    sides = np.stack(
        [np.linalg.norm(p[:, (j + 1) % 3] - p[:, (j + 2) % 3], axis=1) for j in range(3)], axis=1
    )
    order = np.argsort(sides, axis=1)
    tri, sides = np.take_along_axis(tri, order, 1), np.take_along_axis(sides, order, 1)
    keep = sides[:, 0] >= _MIN_SIDE_MM
    return tri[keep], sides[keep]


def _kabsch_batch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """dst_from_src (N, 4, 4) rigid least-squares fits of (N, M, 3) point sets."""
    cs, cd = src.mean(axis=1, keepdims=True), dst.mean(axis=1, keepdims=True)
    u, _, vt = np.linalg.svd(np.einsum("nmi,nmj->nij", src - cs, dst - cd))
    v = np.swapaxes(vt, 1, 2)
    d = np.sign(np.linalg.det(v @ np.swapaxes(u, 1, 2)))
    fix = np.ones((len(src), 3))
    fix[:, 2] = d
    r = (v * fix[:, None, :]) @ np.swapaxes(u, 1, 2)
    out = np.tile(np.eye(4), (len(src), 1, 1))
    out[:, :3, :3] = r
    out[:, :3, 3] = cd[:, 0] - np.einsum("nij,nj->ni", r, cs[:, 0])
    return out


def _support(fits: np.ndarray, local: np.ndarray, tree: cKDTree, tol_mm: float) -> np.ndarray:
    """(N,) int64: distinct known points (``tree``) within ``tol_mm`` of the ``local`` (H, 3)
    points moved by each of ``fits`` (N, 4, 4); two points on one known point count once."""
    moved = local[None] @ np.swapaxes(fits[:, :3, :3], 1, 2) + fits[:, None, :3, 3]
    d, idx = tree.query(moved.reshape(-1, 3), distance_upper_bound=tol_mm)
    n = tree.n
    idx = np.sort(np.where(np.isfinite(d), idx, n).reshape(len(fits), -1), axis=1)
    first = np.concatenate([np.ones((len(fits), 1), bool), idx[:, 1:] != idx[:, :-1]], axis=1)
    return ((idx < n) & first).sum(axis=1)


def _refit(world_from_rig: np.ndarray, local: np.ndarray, tree: cKDTree, tol: float) -> np.ndarray:
    """A triangle's fit refitted (twice) on every stereo point it puts on a known point."""
    for _ in range(2):
        moved = local @ world_from_rig[:3, :3].T + world_from_rig[:3, 3]
        d, idx = tree.query(moved, distance_upper_bound=tol)
        ok = np.isfinite(d)
        if ok.sum() < 3:
            break
        world_from_rig = _kabsch_batch(local[ok][None], tree.data[idx[ok]][None])[0]
    return world_from_rig


def _distinct(a: np.ndarray, b: np.ndarray) -> bool:
    """Two rig_from_world poses further apart than _DISTINCT_MM / _DISTINCT_DEG."""
    dc = np.linalg.norm(invert(a)[:3, 3] - invert(b)[:3, 3])
    cos = (np.trace(a[:3, :3] @ b[:3, :3].T) - 1.0) / 2.0
    return bool(dc > _DISTINCT_MM or np.degrees(np.arccos(np.clip(cos, -1, 1))) > _DISTINCT_DEG)


def cloud_poses(local: np.ndarray, known: np.ndarray, tol_mm: float, seed: int) -> list[np.ndarray]:
    """rig_from_world candidates (best supported first, mutually distinct, at most
    _MAX_FIRST_POSES) rigidly fitting stereo points ``local`` (H, 3) mm in the rig frame onto
    ``known`` (K, 3) mm in the world without correspondences (see the module doc)."""
    tri_h, side_h = _triangles(local, 2)
    tri_k, side_k = _triangles(known, _NEIGHBOURS)
    if len(tri_h) == 0 or len(tri_k) == 0:
        return []
    hits = cKDTree(side_k).query_ball_point(side_h, r=tol_mm, p=np.inf)
    pairs = np.array([(h, k) for h, ks in enumerate(hits) for k in ks], dtype=np.int64)
    if len(pairs) == 0:
        return []
    if len(pairs) > _MAX_FITS:
        pairs = pairs[np.random.default_rng(seed + 1).choice(len(pairs), _MAX_FITS, replace=False)]
    fits = _kabsch_batch(local[tri_h[pairs[:, 0]]], known[tri_k[pairs[:, 1]]])
    rng = np.random.default_rng(seed)
    tree = cKDTree(known)
    # A coarse score on a sample of the stereo points, then the full score of the best fits.
    sample = local[rng.choice(len(local), min(len(local), _SAMPLE), replace=False)]
    best = np.argsort(-_support(fits, sample, tree, tol_mm), kind="stable")[:_RESCORED]
    fits = fits[best]
    scores = _support(fits, local, tree, tol_mm)
    out: list[np.ndarray] = []
    for j in np.argsort(scores, kind="stable")[::-1].tolist():
        if scores[j] < _MIN_SUPPORT:
            break
        pose = invert(_refit(fits[j], local, tree, tol_mm))
        if all(_distinct(pose, o) for o in out):
            out.append(pose)
        if len(out) == _MAX_FIRST_POSES:
            break
    return out


def _coded_rows(views: Views, reg: Registration, station: int) -> np.ndarray:
    coded = np.flatnonzero((views.code != UNCODED) & (views.station == station))
    rows = coded[np.isin(views.code[coded], list(reg.coded_points))]
    # A code read twice in one image is no correspondence.
    key = views.image[rows] * (int(views.code.max()) + 1) + views.code[rows]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    return rows[counts[inv] == 1]


def _coded_first(
    views: Views, solver: PoseSolver, reg: Registration, station: int, params: ReconstructParams
) -> list[np.ndarray]:
    """The resection from three or more distinct known codes in either camera ([] or [pose])."""
    rows = _coded_rows(views, reg, station)
    if len(np.unique(views.code[rows])) < 3:
        return []
    pts = np.array([reg.coded_points[int(c)] for c in views.code[rows]])
    pose, _ = solver.pose(views, rows, pts, params.seed + station)
    return [] if pose is None else [pose]


def _cloud_first(
    views: Views,
    rig: Rig,
    reg: Registration,
    station: int,
    known: np.ndarray,
    params: ReconstructParams,
    epipolar_tolerance_px: float,
) -> list[np.ndarray]:
    """First poses from the station's stereo points (its known codes among them)."""
    local = _stereo_hypotheses(views, rig, station, epipolar_tolerance_px, views.code == UNCODED)
    rows = _coded_rows(views, reg, station)
    codes, _, _ = triangulate_codes(views, rows, rig, {station: np.eye(4)}, 0.0)
    if codes:
        local = np.vstack([local, np.array(list(codes.values()))])
    return cloud_poses(local, known, params.guided_match_mm, params.seed + station)


def _codes_agree(
    views: Views, rig: Rig, reg: Registration, station: int, pose: np.ndarray, tol_px: float
) -> bool:
    """Most of the station's known coded observations reproject within ``tol_px`` (or it has
    none): a pose on a repeated part of the grid puts them on other targets."""
    rows = _coded_rows(views, reg, station)
    if len(rows) == 0:
        return True
    pts = np.array([reg.coded_points[int(c)] for c in views.code[rows]])
    res = reprojection_px(views, rows, pts, rig, cams_from_world(views, rig, {station: pose}))
    return bool(np.mean(np.linalg.norm(res, axis=1) <= tol_px) > 0.5)


def register_by_resection(
    views: Views,
    rig: Rig,
    reg: Registration,
    known_points: np.ndarray,
    params: ReconstructParams,
    epipolar_tolerance_px: float,
    projection_tolerance_px: float,
) -> list[int]:
    """Register the stations still unregistered in ``reg`` against ``known_points`` (K, 3) mm
    (coded and uncoded, world frame) as the module doc says; updates ``reg`` (pose, method
    'resection', inliers, or an extended reason); returns the stations registered."""
    solver = PoseSolver(rig, params)
    added = []
    code_tol = max(projection_tolerance_px, params.ransac_max_error_px)
    for s in sorted(reg.reasons):
        n_first = 0
        verified: list[tuple[int, np.ndarray]] = []
        # The coded resection first (cheap, anchored by codes), the stereo cloud when it fails.
        for kind in ("coded", "cloud"):
            if kind == "coded":
                firsts = _coded_first(views, solver, reg, s, params)
            else:
                firsts = _cloud_first(
                    views, rig, reg, s, known_points, params, epipolar_tolerance_px
                )
            n_first += len(firsts)
            for first in firsts:
                ok, pose, n_in = _refine(
                    views, rig, solver, s, first, known_points, params, projection_tolerance_px
                )
                if ok and _codes_agree(views, rig, reg, s, pose, code_tol):
                    verified.append((n_in, pose))
            if verified:
                break
        verified.sort(key=lambda v: -v[0])
        if not verified:
            reg.reasons[s] += (
                f"; resection from {n_first} first poses (its coded targets, its stereo points"
                f" fitted to the known ones) found none with {params.min_guided_points} "
                "consistent points"
            )
            continue
        n_best, best = verified[0]
        rival = next((n for n, p in verified[1:] if _distinct(p, best)), 0)
        if rival >= _RIVAL_RATIO * n_best:
            reg.reasons[s] += (
                f"; resection ambiguous: two distinct poses fit {n_best} and {rival} known points"
            )
            continue
        reg.poses[s] = best
        reg.method[s] = "resection"
        reg.n_inliers[s] = n_best
        del reg.reasons[s]
        added.append(s)
    return added
