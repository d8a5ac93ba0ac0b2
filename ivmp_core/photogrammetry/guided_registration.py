"""Registering a station that sees too few coded targets for RANSAC (paper section 3.2).

Such a station still sees two or more coded targets in both cameras, and the calibrated pair
triangulates them in its own rig frame. Three or more that span an area fix the pose by a
rigid 3D-3D fit. Collinear ones (a row of targets, often all a corner station sees) fix it up
to a rotation about their line: the station's own stereo hypotheses of uncoded targets
(epipolar pairs, ghosts included) then vote for that angle, each hypothesis against each
known point at the same height along and distance from the line (a Hough vote; ghosts
scatter, true points agree). Either first pose is then verified and refined against every
known point (coded and uncoded) found by projection, in a wide search and then at the
projection tolerance, with RANSAC on all those correspondences. What fails keeps its reason.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.geometry.camera_model import Rig
from ivmp_core.geometry.kinematics import invert, rotation_from_rotvec, transform
from ivmp_core.photogrammetry.rays import (
    UNCODED,
    Views,
    cams_from_world,
    epipolar_distance_px,
    match_projections,
    reprojection_px,
    triangulate,
    world_rays,
)
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.registration import PoseSolver, Registration, triangulate_codes

_SPAN_MM = 50.0  # second principal extent below which coded targets count as collinear
_VOTE_BIN_DEG = 0.5


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """dst_from_src (4x4) rigid least-squares fit of (K, 3) point sets."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return transform(r, (cd - r @ cs).tolist())


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation (3x3) taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rotation_from_rotvec(np.pi * perp / np.linalg.norm(perp))
    return rotation_from_rotvec(axis / s * np.arctan2(s, c))


def _line_pose(
    src: np.ndarray, dst: np.ndarray, hyp: np.ndarray, known: np.ndarray, tol_mm: float
) -> tuple[np.ndarray | None, int]:
    """world_from_rig from collinear coded points (src in the rig, dst in the world) and the
    angle about their line voted by stereo hypotheses ``hyp`` (H, 3, rig) against ``known``
    (K, 3, world); None when no angle collects votes. Returns the peak's vote count too."""
    a_s = np.linalg.svd(src - src.mean(axis=0))[2][0]
    a_d = np.linalg.svd(dst - dst.mean(axis=0))[2][0]
    if ((src[-1] - src[0]) @ a_s) * ((dst[-1] - dst[0]) @ a_d) < 0:
        a_s = -a_s
    r0 = _align(a_s, a_d)
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    p = (hyp - cs) @ r0.T
    q = known - cd
    hp, hq = p @ a_d, q @ a_d
    rp, rq = p - np.outer(hp, a_d), q - np.outer(hq, a_d)
    dp, dq = np.linalg.norm(rp, axis=1), np.linalg.norm(rq, axis=1)
    ip, iq = np.nonzero(
        (np.abs(hp[:, None] - hq[None]) < tol_mm)
        & (np.abs(dp[:, None] - dq[None]) < tol_mm)
        & (dq[None] > 10.0 * tol_mm)
    )
    if len(ip) == 0:
        return None, 0
    cross = np.einsum("ij,ij->i", np.cross(rp[ip], rq[iq]), np.broadcast_to(a_d, (len(ip), 3)))
    angle = np.degrees(np.arctan2(cross, np.einsum("ij,ij->i", rp[ip], rq[iq])))
    bins = np.floor((angle + 180.0) / _VOTE_BIN_DEG).astype(np.int64)
    n_bins = int(round(360.0 / _VOTE_BIN_DEG))
    votes = np.bincount(bins % n_bins, minlength=n_bins)
    votes = votes + np.roll(votes, 1)  # a peak straddling two bins
    peak = int(np.argmax(votes))
    near = (bins % n_bins == peak) | (bins % n_bins == (peak - 1) % n_bins)
    ref = np.radians(angle[near][0])
    theta = ref + float(np.mean(np.angle(np.exp(1j * (np.radians(angle[near]) - ref)))))
    r = rotation_from_rotvec(a_d * theta) @ r0
    return transform(r, (cd - r @ cs).tolist()), int(votes[peak])


def _stereo_hypotheses(
    views: Views, rig: Rig, station: int, tol_px: float, free: np.ndarray
) -> np.ndarray:
    """(H, 3) mm in the station's rig frame: every epipolar pair of its free uncoded rows."""
    rows = np.flatnonzero(free & (views.station == station))
    m, a = rows[views.camera[rows] == 0], rows[views.camera[rows] == 1]
    if len(m) == 0 or len(a) == 0:
        return np.zeros((0, 3))
    ii, jj = np.nonzero(epipolar_distance_px(views.xy[m], views.xy[a], rig) <= tol_px)
    cfw = cams_from_world(views, rig, {station: np.eye(4)})
    centres, dirs = world_rays(views, np.concatenate([m[ii], a[jj]]), cfw)
    grp = np.concatenate([np.arange(len(ii)), np.arange(len(ii))])
    pts, _ = triangulate(centres, dirs, grp, len(ii))
    return pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)]


def register_guided(
    views: Views,
    rig: Rig,
    reg: Registration,
    known_points: np.ndarray,
    params: ReconstructParams,
    epipolar_tolerance_px: float,
    projection_tolerance_px: float,
) -> list[int]:
    """Register the unregistered stations of ``reg`` that see >= 2 known coded targets in
    both cameras (see the module doc); ``known_points`` (K, 3) mm, coded and uncoded.
    Updates ``reg`` (pose, method 'coded+guided', or an extended reason); returns the
    stations registered."""
    solver = PoseSolver(rig, params)
    added = []
    coded = np.flatnonzero(views.code != UNCODED)
    for s in sorted(reg.reasons):
        rows = coded[
            (views.station[coded] == s) & np.isin(views.code[coded], list(reg.coded_points))
        ]
        per_cam = [set(views.code[rows[views.camera[rows] == c]].tolist()) for c in (0, 1)]
        common = np.array(sorted(per_cam[0] & per_cam[1]), dtype=np.int64)
        local, _, _ = triangulate_codes(
            views, rows[np.isin(views.code[rows], common)], rig, {s: np.eye(4)}, 0.0
        )
        ids = [int(c) for c in common if int(c) in local]
        if len(ids) < 2:
            if len(rows):
                reg.reasons[s] += (
                    f"; {len(ids)} of them in both cameras, too few for a guided registration (2)"
                )
            continue
        src = np.array([local[c] for c in ids])
        dst = np.array([reg.coded_points[c] for c in ids])
        if len(ids) >= 3 and np.linalg.svd(src - src.mean(axis=0), compute_uv=False)[1] > _SPAN_MM:
            first: np.ndarray | None = _kabsch(src, dst)
        else:
            hyp = _stereo_hypotheses(views, rig, s, epipolar_tolerance_px, views.code == UNCODED)
            first, _ = _line_pose(src, dst, hyp, known_points, params.guided_match_mm)
        ok, pose, n_in = False, np.eye(4), 0
        if first is not None:
            ok, pose, n_in = _refine(
                views, rig, solver, s, invert(first), known_points, params, projection_tolerance_px
            )
        if ok:
            reg.poses[s] = pose
            reg.method[s] = "coded+guided"
            reg.n_inliers[s] = n_in
            del reg.reasons[s]
            added.append(s)
        else:
            reg.reasons[s] += (
                f"; guided registration from its {len(ids)} coded targets in both cameras "
                f"found fewer than {params.min_guided_points} consistent points"
            )
    return added


def _refine(
    views: Views,
    rig: Rig,
    solver: PoseSolver,
    station: int,
    pose: np.ndarray,
    known: np.ndarray,
    params: ReconstructParams,
    tol_px: float,
) -> tuple[bool, np.ndarray, int]:
    """Match known points by projection and re-estimate, wide then tight; (ok, pose, inliers)."""
    imgs = np.isin(views.image, views.images_of(station))
    for search_px in (params.guided_search_px, tol_px, tol_px):
        found = match_projections(
            views, rig, cams_from_world(views, rig, {station: pose}), imgs, known, search_px
        )
        obs, pts = found.rows, known[found.point_ids]
        if len(obs) < params.min_guided_points:
            return False, pose, 0
        new_pose, inl = solver.pose(views, obs, pts, params.seed + station)
        if new_pose is None or inl.sum() < params.min_guided_points:
            return False, pose, 0
        pose = new_pose
    res = reprojection_px(
        views, obs[inl], pts[inl], rig, cams_from_world(views, rig, {station: pose})
    )
    rms = float(np.sqrt(np.mean((res**2).sum(axis=1))))
    return rms <= params.max_station_rms_px, pose, int(inl.sum())
