"""Uncoded-target matching over the registered stations (paper section 3.2).

Uncoded targets carry no ID, so correspondences come from geometry alone, in four steps:

1. Observations that fall on the projection of a coded point are that coded target (a ring
   that did not decode) and leave the pool.
2. Within each registered station's calibrated pair, every main/assistant pair closer to the
   epipolar line than the epipolar tolerance, in front of both cameras, is a hypothesis; it is
   triangulated from the two rays.
3. Each hypothesis is projected into every other registered image: an image where exactly one
   observation lies within the projection tolerance supports it (two = that image is
   ambiguous and does not count). A hypothesis needs ``min_support_images`` supports; when a
   main or assistant observation keeps two supported hypotheses, neither is taken (logged
   ambiguous: no guess).
4. Accepted hypotheses and their supports are joined into tracks (connected components); an
   image contributing two observations to one track drops both (logged); each track is
   triangulated from all its rays, observations off by more than the projection tolerance
   leave it; tracks closer than ``merge_distance_mm`` are one target reached from two
   disjoint groups of stations and are joined; a last projection pass adds observations of
   registered images that only back-projection can find (mutually nearest, one to one).

Tolerances come from the data: the epipolar one from the coded pairs' epipolar distances
(this is where a calibration error shows), the projection one from the coded points'
reprojection residuals (pose and point quality), each ``tolerance_sigma_factor`` robust sigmas,
bounded below and above by the parameters.

The four steps share one tolerance model and hand their tracks on in order; the module is read
top to bottom and stays whole at ~410 lines (its parameters are `reconstruct_params`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.rays import (
    UNCODED,
    ProjectionMatches,
    Views,
    cams_from_world,
    epipolar_distance_px,
    match_projections,
    reprojection_px,
    triangulate,
    triangulate_robust,
    world_rays,
)
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.registration import Registration, outlier_limit_px


@dataclass(frozen=True)
class LogEntry:
    """An observation left unmatched: ``row``; candidate observation rows and candidate points
    (``candidate_tracks``: uncoded track indices; ``candidate_codes``: coded target ids)."""

    row: int
    reason: str
    candidate_rows: tuple[int, ...] = ()
    candidate_tracks: tuple[int, ...] = ()
    candidate_codes: tuple[int, ...] = ()


@dataclass(frozen=True)
class Matching:
    """Result per observation row (N): ``track`` (N,) int64 uncoded track index or -1,
    ``coded_as`` (N,) int64 coded target an uncoded row was assigned to by projection or -1,
    ``how`` (N,) object 'epipolar' / 'projection' / ''. ``points`` (T, 3) mm per track.
    ``log``: rows left unmatched with a reason. Tolerances used, px."""

    track: np.ndarray
    coded_as: np.ndarray
    how: np.ndarray
    points: np.ndarray
    log: tuple[LogEntry, ...]
    epipolar_tolerance_px: float
    projection_tolerance_px: float


def epipolar_tolerance_px(
    views: Views, rig: Rig, reg: Registration, params: ReconstructParams
) -> float:
    """The coded pairs' robust epipolar spread times the tolerance factor (px), bounded."""
    used = np.flatnonzero(reg.coded_used)
    d = []
    for s in reg.poses:
        rows = used[views.station[used] == s]
        m = rows[views.camera[rows] == 0]
        a = rows[views.camera[rows] == 1]
        common, im, ia = np.intersect1d(views.code[m], views.code[a], return_indices=True)
        if len(common):
            d.append(np.diag(epipolar_distance_px(views.xy[m[im]], views.xy[a[ia]], rig)))
    dist = np.concatenate(d) if d else np.zeros(0)
    # |epipolar distance| of a true pair is half-normal: median = 0.6745 sigma.
    sigma = float(np.median(dist)) / 0.6745 if len(dist) else 0.0
    floor = float(np.median(views.sigma_px[used])) * np.sqrt(2.0) if len(used) else 0.0
    k = params.tolerance_sigma_factor * max(sigma, floor)
    return float(np.clip(k, params.epipolar_min_tolerance_px, params.max_tolerance_px))


def match_uncoded(views: Views, rig: Rig, reg: Registration, params: ReconstructParams) -> Matching:
    """Tracks of the uncoded targets seen by the registered stations (see the module doc)."""
    n = len(views.code)
    cfw = cams_from_world(views, rig, reg.poses)
    in_reg = np.isin(views.image, list(cfw))
    pool = (views.code == UNCODED) & in_reg
    reason: dict[int, LogEntry] = {}
    used = np.flatnonzero(reg.coded_used)
    codes = np.array(sorted(reg.coded_points), dtype=np.int64)
    code_pts = np.array([reg.coded_points[int(c)] for c in codes]).reshape(-1, 3)
    if len(used):
        pts_used = np.array([reg.coded_points[int(c)] for c in views.code[used]])
        res = np.linalg.norm(reprojection_px(views, used, pts_used, rig, cfw), axis=1)
    else:
        res = np.zeros(0)
    tol_p = outlier_limit_px(res, params)
    tol_e = epipolar_tolerance_px(views, rig, reg, params)

    # 1. Undecoded coded targets.
    coded_as = np.full(n, -1, dtype=np.int64)
    hit = match_projections(views, rig, cfw, pool, code_pts, tol_p)
    coded_as[hit.rows] = codes[hit.point_ids]
    pool[hit.rows] = False
    for r, cand in zip(hit.ambiguous_rows.tolist(), hit.ambiguous_candidates, strict=True):
        reason[r] = LogEntry(
            r,
            "ambiguous: two coded targets project within tolerance",
            candidate_codes=tuple(int(c) for c in codes[cand]),
        )
    for r, c in zip(hit.crowded_rows.tolist(), hit.crowded_point.tolist(), strict=True):
        reason[r] = LogEntry(
            r,
            "ambiguous: two observations within tolerance of a coded target's projection",
            candidate_codes=(int(codes[c]),),
        )
    pool[hit.ambiguous_rows] = False
    pool[hit.crowded_rows] = False

    # 2. Epipolar hypotheses per station.
    hyp_i, hyp_j, hyp_s = [], [], []
    for s in sorted(reg.poses):
        rows = np.flatnonzero(pool & (views.station == s))
        m = rows[views.camera[rows] == 0]
        a = rows[views.camera[rows] == 1]
        if len(m) == 0 or len(a) == 0:
            continue
        ii, jj = np.nonzero(epipolar_distance_px(views.xy[m], views.xy[a], rig) <= tol_e)
        hyp_i.append(m[ii])
        hyp_j.append(a[jj])
        hyp_s.append(np.full(len(ii), s, dtype=np.int64))
    hi = np.concatenate(hyp_i) if hyp_i else np.zeros(0, np.int64)
    hj = np.concatenate(hyp_j) if hyp_j else np.zeros(0, np.int64)
    hs = np.concatenate(hyp_s) if hyp_s else np.zeros(0, np.int64)
    nh = len(hi)
    rows2 = np.concatenate([hi, hj])
    centres, dirs = world_rays(views, rows2, cfw)
    grp = np.concatenate([np.arange(nh), np.arange(nh)])
    hx, spread = triangulate(centres, dirs, grp, nh)
    ahead = np.ones(nh, dtype=bool)
    for half in (slice(0, nh), slice(nh, 2 * nh)):
        ahead &= np.einsum("mi,mi->m", hx - centres[half], dirs[half]) > 0
    valid = np.isfinite(hx).all(axis=1) & ahead & (spread >= params.min_triangulation_angle_deg)

    # 3. Support from the other registered images.
    sup = match_projections(
        views,
        rig,
        cfw,
        pool,
        np.where(valid[:, None], hx, np.nan),
        tol_p,
        mutual=False,
        skip_station=hs,
    )
    support = np.bincount(sup.point_ids, minlength=nh)
    passing = valid & (support >= params.min_support_images)
    per_i = np.bincount(hi[passing], minlength=n)
    per_j = np.bincount(hj[passing], minlength=n)
    accepted = passing & (per_i[hi] == 1) & (per_j[hj] == 1)
    for side, other, per in ((hi, hj, per_i), (hj, hi, per_j)):
        for r in np.unique(side[passing & (per[side] > 1)]).tolist():
            cand = tuple(sorted(int(x) for x in other[passing & (side == r)]))
            reason[r] = LogEntry(
                r,
                f"ambiguous: {len(cand)} epipolar candidates supported by other images",
                candidate_rows=cand,
            )

    # 4. Tracks.
    track, how = _cluster_tracks(views, hx, hi, hj, accepted, sup, params.merge_distance_mm, reason)
    points, track = _triangulate_tracks(views, rig, cfw, track, tol_p, params, reason)
    pairs = cKDTree(points).query_pairs(params.merge_distance_mm, output_type="ndarray")
    if len(pairs):  # one target reached by two disjoint groups of stations: one track
        first = np.array([np.flatnonzero(track == t)[0] for t in range(len(points))])
        rows = np.flatnonzero(track >= 0)
        src = np.concatenate([rows, first[pairs[:, 0]]])
        dst = np.concatenate([first[track[rows]], first[pairs[:, 1]]])
        track = _drop_image_conflicts(views, _components(src, dst, n), reason)
        points, track = _triangulate_tracks(views, rig, cfw, track, tol_p, params, reason)
    free = pool & (track < 0)
    late = match_projections(views, rig, cfw, free, points, tol_p)
    track[late.rows] = late.point_ids
    how[late.rows] = "projection"
    # Ambiguous rows name their candidate tracks by the numbering after the last pass.
    late_log = [
        (r, "ambiguous: two uncoded targets project within tolerance", tuple(cand.tolist()))
        for r, cand in zip(late.ambiguous_rows.tolist(), late.ambiguous_candidates, strict=True)
    ] + [
        (r, "ambiguous: two observations within tolerance of a target's projection", (c,))
        for r, c in zip(late.crowded_rows.tolist(), late.crowded_point.tolist(), strict=True)
    ]
    before = track.copy()
    points, track = _triangulate_tracks(views, rig, cfw, track, tol_p, params, reason)
    renumber = {int(a): int(b) for a, b in zip(before, track, strict=True) if a >= 0 and b >= 0}
    for r, why, cand in late_log:
        kept = tuple(renumber[c] for c in cand if c in renumber)
        reason[r] = LogEntry(r, why, candidate_tracks=kept)
    how[track < 0] = ""
    for r in np.flatnonzero(pool & (track < 0)).tolist():
        if r not in reason:
            reason[r] = LogEntry(
                r, "no match: no supported epipolar candidate and no track projects onto it"
            )
    for r in np.flatnonzero((views.code == UNCODED) & ~in_reg).tolist():
        reason[r] = LogEntry(r, "image of a station that is not registered")
    log = tuple(reason[r] for r in sorted(reason) if track[r] < 0 and coded_as[r] < 0)
    return Matching(
        track=track,
        coded_as=coded_as,
        how=how,
        points=points,
        log=log,
        epipolar_tolerance_px=tol_e,
        projection_tolerance_px=tol_p,
    )


def _cluster_tracks(
    views: Views,
    hx: np.ndarray,
    hi: np.ndarray,
    hj: np.ndarray,
    accepted: np.ndarray,
    sup: ProjectionMatches,
    merge_mm: float,
    reason: dict[int, LogEntry],
) -> tuple[np.ndarray, np.ndarray]:
    """Tracks from accepted hypotheses: hypotheses within ``merge_mm`` of each other in 3D are
    one target (a cluster); each row goes to the cluster that claims it most often (its
    epipolar pairs and supports), a tie is no guess; a cluster keeps one row per image, the
    most claimed (a tie drops them). Joining rows instead of hypotheses would let one wrong
    support chain two targets together and lose both. Returns track (N,) and how (N,)."""
    n = len(views.code)
    track = np.full(n, -1, dtype=np.int64)
    how = np.full(n, "", dtype=object)
    acc = np.flatnonzero(accepted)
    if len(acc) == 0:
        return track, how
    pairs = cKDTree(hx[acc]).query_pairs(merge_mm, output_type="ndarray").reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(acc),) * 2)
    n_cl, cl = connected_components(graph, directed=False)
    cl_of = np.full(len(hi), -1, dtype=np.int64)
    cl_of[acc] = cl
    sup_ok = accepted[sup.point_ids]
    rows = np.concatenate([hi[acc], hj[acc], sup.rows[sup_ok]])
    clus = np.concatenate([cl, cl, cl_of[sup.point_ids[sup_ok]]])
    epi = np.concatenate([np.ones(2 * len(acc), bool), np.zeros(int(sup_ok.sum()), bool)])
    key, inv, count = np.unique(rows * n_cl + clus, return_inverse=True, return_counts=True)
    by_epi = np.zeros(len(key), dtype=bool)
    np.logical_or.at(by_epi, inv, epi)
    k_row, k_cl = key // n_cl, key % n_cl
    # Per row the most claiming cluster; a tie between two clusters is no guess.
    order = np.lexsort((-count, k_row))
    k_row, k_cl, count, by_epi = k_row[order], k_cl[order], count[order], by_epi[order]
    first = np.r_[True, k_row[1:] != k_row[:-1]]
    tie = first & np.r_[(k_row[1:] == k_row[:-1]) & (count[1:] == count[:-1]), False]
    for r in k_row[tie].tolist():
        reason[r] = LogEntry(r, "conflict: claimed equally by two candidate targets")
    win = first & ~tie
    track[k_row[win]] = k_cl[win]
    how[k_row[win]] = np.where(by_epi[win], "epipolar", "projection")
    # One row per image and cluster: the most claimed one.
    w_row, w_cl, w_cnt = k_row[win], k_cl[win], count[win]
    img = views.image[w_row]
    order = np.lexsort((-w_cnt, img, w_cl))
    w_row, w_cl, w_cnt, img = w_row[order], w_cl[order], w_cnt[order], img[order]
    same = (w_cl[1:] == w_cl[:-1]) & (img[1:] == img[:-1])
    head = np.r_[True, ~same]
    dup = ~head  # every row after the first of its (cluster, image)
    tied_head = head & np.r_[same & (w_cnt[1:] == w_cnt[:-1]), False]
    for r, c in zip(w_row[dup | tied_head].tolist(), w_cl[dup | tied_head].tolist(), strict=True):
        others = tuple(int(x) for x in w_row[(w_cl == c) & (img == views.image[r]) & (w_row != r)])
        reason[r] = LogEntry(
            r,
            "conflict: another observation of this image joined the same track",
            candidate_rows=others,
        )
    track[w_row[dup | tied_head]] = -1
    how[track < 0] = ""
    # Number the tracks in order of their smallest row (deterministic).
    live = np.flatnonzero(track >= 0)
    ids, first_row = np.unique(track[live], return_index=True)
    rank = np.empty(len(ids), dtype=np.int64)
    rank[np.argsort(live[first_row], kind="stable")] = np.arange(len(ids))
    track[live] = rank[np.searchsorted(ids, track[live])]
    return track, how


def _components(src: np.ndarray, dst: np.ndarray, n: int) -> np.ndarray:
    """(N,) int64 component index of rows joined by edges src-dst, -1 for rows on no edge;
    components numbered in order of their smallest row (deterministic)."""
    track = np.full(n, -1, dtype=np.int64)
    if len(src) == 0:
        return track
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    members = np.unique(np.concatenate([src, dst]))
    _, first = np.unique(labels[members], return_index=True)
    order = {int(labels[members[f]]): k for k, f in enumerate(sorted(first))}
    track[members] = [order[int(labels[m])] for m in members]
    return track


def _drop_image_conflicts(
    views: Views, track: np.ndarray, reason: dict[int, LogEntry]
) -> np.ndarray:
    """A target is seen once per image: rows of one track in one image all leave it."""
    rows = np.flatnonzero(track >= 0)
    key = track[rows] * len(views.image_ids) + views.image[rows]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    bad = rows[counts[inv] > 1]
    for r in bad.tolist():
        others = tuple(int(x) for x in rows[(key == key[rows == r][0]) & (rows != r)])
        reason[r] = LogEntry(
            r,
            "conflict: another observation of this image joined the same track",
            candidate_rows=others,
        )
    out = track.copy()
    out[bad] = -1
    return out


def _incoherent(
    views: Views, rows: np.ndarray, res: np.ndarray, params: ReconstructParams, k: int = 6
) -> np.ndarray:
    """(M,) bool rows whose residual vector differs from the median of their ``k`` nearest
    neighbours' in the same image by more than the tolerance factor times the robust spread
    of such differences. A calibration error makes a smooth residual field, which the
    projection tolerance must allow for (px, not tenths); a wrong detection that happens to
    lie within it does not follow its neighbours."""
    diff = np.full(len(rows), np.nan)
    img = views.image[rows]
    for i in np.unique(img):
        sel = np.flatnonzero(img == i)
        if len(sel) <= k:
            continue
        _, nn = cKDTree(views.uv_px[rows[sel]]).query(views.uv_px[rows[sel]], k=k + 1)
        local = np.median(res[sel][nn[:, 1:]], axis=1)
        diff[sel] = np.linalg.norm(res[sel] - local, axis=1)
    good = diff[np.isfinite(diff)]
    if len(good) == 0:
        return np.zeros(len(rows), dtype=bool)
    limit = params.tolerance_sigma_factor * float(np.median(good)) / 1.1774
    limit = max(limit, params.epipolar_min_tolerance_px)
    return np.isfinite(diff) & (diff > limit)


def _triangulate_tracks(
    views: Views,
    rig: Rig,
    cfw: dict[int, np.ndarray],
    track: np.ndarray,
    tol_px: float,
    params: ReconstructParams,
    reason: dict[int, LogEntry],
) -> tuple[np.ndarray, np.ndarray]:
    """Points (T, 3) of the tracks that survive; rows with residuals above ``tol_px`` leave
    their track; tracks left with fewer than two stations' worth of rays vanish. Renumbers."""
    out = track.copy()
    rows = np.flatnonzero(out >= 0)
    ids, grp = np.unique(out[rows], return_inverse=True)
    angle = params.min_triangulation_angle_deg
    tri = triangulate_robust(views, rows, grp, len(ids), rig, cfw, tol_px, angle)
    gone = ~tri.kept | ~tri.ok[grp]
    for r, e in zip(rows[gone].tolist(), tri.residual_px[gone].tolist(), strict=True):
        reason[r] = LogEntry(r, f"left its track: residual {e:.2f} px > {tol_px:.2f} px")
    out[rows[gone]] = -1
    rows, grp = rows[~gone], grp[~gone]
    res = reprojection_px(views, rows, tri.points[grp], rig, cfw)
    odd = _incoherent(views, rows, res, params)
    for r, e in zip(rows[odd].tolist(), np.linalg.norm(res[odd], axis=1).tolist(), strict=True):
        reason[r] = LogEntry(r, f"left its track: residual {e:.2f} px unlike its neighbours'")
    out[rows[odd]] = -1
    rows = np.flatnonzero(out >= 0)
    ids, grp = np.unique(out[rows], return_inverse=True)
    n_img = np.bincount(grp, minlength=len(ids))
    keep = n_img >= params.min_track_images
    centres, dirs = world_rays(views, rows, cfw)
    pts, _ = triangulate(centres, dirs, grp, len(ids))
    remap = np.full(len(ids), -1, dtype=np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    out[rows] = remap[grp]
    for r in rows[~keep[grp]].tolist():
        reason[r] = LogEntry(r, f"track too short (< {params.min_track_images} images)")
    return pts[keep], out
