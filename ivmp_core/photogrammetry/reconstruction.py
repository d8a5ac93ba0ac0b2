"""The initial reconstruction: registered stations, matched targets, first 3D points.

`reconstruct` registers the stations from the coded targets (`registration`), matches the
uncoded targets (`matching`), registers the stations with too few coded targets against
everything known so far (`guided_registration`, then `resection` for those with fewer than two
known codes in both cameras; rounds until none is added) and matches again, joins the two
tracks of one target that matching left apart (`track_merge`), then triangulates every target from all its
rays. The result is the bundle adjustment's starting point; its world frame is the rig
frame of the first station (metric through the calibrated baseline), its points carry
~0.1-0.3 mm of triangulation error until the adjustment.

Labels: a coded target is its code as a decimal string ("17"); uncoded targets are
``u0001``... in order along the object's long axis (first principal axis of all points,
pointing from the first station to the last), then along the second; the same input gives
the same labels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import pycolmap

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.geometry.kinematics import invert, pose_record
from ivmp_core.photogrammetry.colmap_rig import (
    CAMERA_IDS,
    RIG_ID,
    camera_sensor,
    rig_to_colmap,
    rigid_to_colmap,
    to_colmap_pixels,
)
from ivmp_core.photogrammetry.guided_registration import register_guided
from ivmp_core.photogrammetry.matching import Matching, match_uncoded
from ivmp_core.photogrammetry.rays import (
    UNCODED,
    Views,
    cams_from_world,
    prepare_views,
    reprojection_px,
    triangulate,
    world_rays,
)
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.registration import (
    Registration,
    images_off_rig,
    refine_coded_points,
    register_coded,
)
from ivmp_core.photogrammetry.resection import register_by_resection
from ivmp_core.photogrammetry.track_merge import merge_split_tracks

_MAX_ROUNDS = 3


@dataclass(frozen=True)
class InitialReconstruction:
    """What `reconstruct` returns (columns in COMMON order; units in the names).

    ``poses``: station_id I64, registered BOOL, method STR, reason STR|None, n_inliers I64,
    qw, qx, qy, qz, tx_mm, ty_mm, tz_mm (rig_from_world of the station's frame; NaN when not
    registered). ``tracks``: obs_index I64, image_id STR, target_id STR, how STR ('code' |
    'epipolar' | 'projection'), residual_px F64. ``points``: target_id STR, x_mm, y_mm, z_mm
    F64, n_obs I64, coded BOOL. ``match_log``: image_id STR, obs_index I64,
    candidate_target_ids STR, candidate_obs_index STR (comma-separated), reason STR.
    ``model``: the same as a pycolmap Reconstruction (rig, frames, images, points).
    ``summary``: tolerances, first station, rig fit, counts.
    """

    poses: pd.DataFrame
    tracks: pd.DataFrame
    points: pd.DataFrame
    match_log: pd.DataFrame
    model: pycolmap.Reconstruction
    summary: dict[str, Any]


def reconstruct(
    observations: pd.DataFrame,
    images: pd.DataFrame,
    rig: Rig,
    params: ReconstructParams,
    rough_rig: bool = False,
) -> InitialReconstruction:
    """Initial reconstruction from extracted observations (see the module doc).

    Args:
        observations: OBSERVATIONS columns (image_id, u_px, v_px, code_id, sigma_px, ...);
            row position = ``obs_index``.
        images: image_id, station_id, camera ('main' | 'assistant'), and width_px, height_px
            when known (checked against the rig).
        rig: the calibrated rig (never the simulator's truth).
        rough_rig: the rig is a self-calibration's first estimate (`register_coded`).
    Raises:
        InputError (one line) for empty or inconsistent input, no coded targets, a rig that
        does not fit the images, fewer than two registrable stations.
    """
    views = prepare_views(observations, images, rig, params.default_sigma_px)
    reg = register_coded(views, rig, params, rough_rig)
    match = match_uncoded(views, rig, reg, params)
    # Weakly coded stations, against everything known so far; each round's new stations add
    # points the next round can use.
    base = dict(reg.reasons)
    for _ in range(_MAX_ROUNDS):
        if not reg.reasons:
            break
        reg.reasons = {s: base[s] for s in reg.reasons}  # one round's explanation, not three
        known = np.vstack([np.array(list(reg.coded_points.values())).reshape(-1, 3), match.points])
        tols = (match.epipolar_tolerance_px, match.projection_tolerance_px)
        added = register_guided(views, rig, reg, known, params, *tols)
        added += register_by_resection(views, rig, reg, known, params, *tols)
        if not added:
            break
        refine_coded_points(views, rig, reg, params, _excluded(reg, len(views.code)))
        match = match_uncoded(views, rig, reg, params)
    if len(reg.poses) < 2:
        why = "; ".join(f"station {s}: {r}" for s, r in sorted(reg.reasons.items()))
        raise InputError(f"only {len(reg.poses)} station could be registered (need 2): {why}"[:600])
    return _assemble(views, rig, reg, match, params.split_merge_mm)


def _excluded(reg: Registration, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[list(reg.rejected)] = True
    return mask


def _assemble(
    views: Views, rig: Rig, reg: Registration, match: Matching, split_mm: float
) -> InitialReconstruction:
    n = len(views.code)
    cfw = cams_from_world(views, rig, reg.poses)
    # Target index per row: coded targets first (by code), then uncoded tracks.
    codes = np.array(sorted(reg.coded_points), dtype=np.int64)
    target = np.full(n, -1, dtype=np.int64)
    how = np.full(n, "", dtype=object)
    used = reg.coded_used & np.isin(views.code, codes)
    target[used] = np.searchsorted(codes, views.code[used])
    how[used] = "code"
    late = match.coded_as >= 0
    target[late] = np.searchsorted(codes, match.coded_as[late])
    how[late] = "projection"
    unc = match.track >= 0
    target[unc] = len(codes) + match.track[unc]
    how[unc] = match.how[unc]
    rows = np.flatnonzero(target >= 0)
    n_t = len(codes) + len(match.points)
    tol = match.projection_tolerance_px
    joined, new_index, n_joins = merge_split_tracks(
        views, rig, cfw, rows, target[rows], len(codes), n_t, tol, split_mm
    )
    target[rows] = joined
    n_t = int(new_index.max()) + 1 if n_t else 0
    centres, dirs = world_rays(views, rows, cfw)
    pts, _ = triangulate(centres, dirs, target[rows], n_t)
    res = np.linalg.norm(reprojection_px(views, rows, pts[target[rows]], rig, cfw), axis=1)

    labels = [str(int(c)) for c in codes] + _uncoded_labels(pts[len(codes) :], reg)
    # Uncoded labels follow their position, so the table rows follow the labels too.
    order = np.concatenate(
        [np.arange(len(codes)), len(codes) + np.argsort(labels[len(codes) :], kind="stable")]
    )
    rank = np.empty(n_t, dtype=np.int64)
    rank[order] = np.arange(n_t)
    n_obs = np.bincount(target[rows], minlength=n_t)
    points = pd.DataFrame(
        {
            "target_id": [labels[k] for k in order],
            "x_mm": pts[order, 0],
            "y_mm": pts[order, 1],
            "z_mm": pts[order, 2],
            "n_obs": n_obs[order].astype(np.int64),
            "coded": order < len(codes),
        }
    )
    tracks = pd.DataFrame(
        {
            "obs_index": views.obs_index[rows],
            "image_id": [views.image_ids[k] for k in views.image[rows]],
            "target_id": [labels[t] for t in target[rows]],
            "how": how[rows].astype(str),
            "residual_px": res,
        }
    )
    return InitialReconstruction(
        poses=_poses_table(views, reg),
        tracks=tracks,
        points=points,
        match_log=_log_table(views, reg, match, [labels[k] for k in new_index], len(codes), target),
        model=build_model(views, rig, reg.poses, rows, rank[target[rows]], pts[order]),
        summary={
            "first_station": reg.first_station,
            "first_skipped": {str(k): v for k, v in reg.first_skipped.items()},
            "images_off_rig": images_off_rig(views, reg),
            "rig_fit_rms_px": reg.rig_fit_rms_px,
            "pairing_suspects": {str(s): r for s, r in sorted(reg.pairing_suspects.items())},
            "pairing_hint": reg.pairing_hint,
            "epipolar_tolerance_px": match.epipolar_tolerance_px,
            "projection_tolerance_px": match.projection_tolerance_px,
            "n_registered": len(reg.poses),
            "n_stations": len(views.stations),
            "n_points": n_t,
            "n_split_tracks_joined": n_joins,
            "n_coded_points": len(codes),
            "n_track_observations": len(rows),
            "n_observations": n,
            "residual_rms_px": float(np.sqrt(np.mean(res**2))) if len(res) else float("nan"),
        },
    )


def _uncoded_labels(pts: np.ndarray, reg: Registration) -> list[str]:
    """u0001... by position along the first principal axis (sign: first -> last station)."""
    if len(pts) == 0:
        return []
    centred = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    stations = sorted(reg.poses)
    along = invert(reg.poses[stations[-1]])[:3, 3] - invert(reg.poses[stations[0]])[:3, 3]
    axes = vt[:2].copy()
    if axes[0] @ along < 0:
        axes[0] = -axes[0]
    if axes[1] @ np.array([0.0, 0.0, 1.0]) < 0:
        axes[1] = -axes[1]
    s = centred @ axes.T
    rank = np.lexsort((s[:, 1], s[:, 0]))
    labels = [""] * len(pts)
    for k, idx in enumerate(rank.tolist()):
        labels[idx] = f"u{k + 1:04d}"
    return labels


def _poses_table(views: Views, reg: Registration) -> pd.DataFrame:
    recs = []
    nan_pose = {k: float("nan") for k in ("qw", "qx", "qy", "qz", "tx_mm", "ty_mm", "tz_mm")}
    for s in views.stations.tolist():
        ok = s in reg.poses
        recs.append(
            {
                "station_id": s,
                "registered": ok,
                "method": reg.method.get(s, "") if ok else "",
                "reason": None if ok else reg.reasons.get(s, "not registered"),
                "n_inliers": int(reg.n_inliers.get(s, 0)),
                **(pose_record(reg.poses[s]) if ok else nan_pose),
            }
        )
    df = pd.DataFrame(recs)
    df["station_id"] = df["station_id"].astype(np.int64)
    df["n_inliers"] = df["n_inliers"].astype(np.int64)
    return df


def _log_table(
    views: Views,
    reg: Registration,
    match: Matching,
    labels: list[str],
    n_codes: int,
    target: np.ndarray,
) -> pd.DataFrame:
    recs = []
    for r, why in sorted(reg.rejected.items()):
        if target[r] < 0:
            recs.append((r, str(views.code[r]), "", why))
    for e in match.log:
        cand = [labels[n_codes + t] for t in e.candidate_tracks] + [
            str(c) for c in e.candidate_codes
        ]
        recs.append((e.row, ",".join(cand), ",".join(str(x) for x in e.candidate_rows), e.reason))
    unreg = np.flatnonzero((views.code != UNCODED) & ~np.isin(views.station, list(reg.poses)))
    recs += [
        (int(r), str(views.code[r]), "", "image of a station that is not registered") for r in unreg
    ]
    recs.sort(key=lambda t: t[0])
    return pd.DataFrame(
        {
            "image_id": pd.Series(
                [views.image_ids[views.image[r]] for r, *_ in recs], dtype=object
            ),
            "obs_index": np.array([r for r, *_ in recs], dtype=np.int64),
            "candidate_target_ids": pd.Series([c for _, c, _, _ in recs], dtype=object),
            "candidate_obs_index": pd.Series([o for _, _, o, _ in recs], dtype=object),
            "reason": pd.Series([w for *_, w in recs], dtype=object),
        }
    )


def build_model(
    views: Views,
    rig: Rig,
    poses: dict[int, np.ndarray],
    rows: np.ndarray,
    target: np.ndarray,
    points: np.ndarray,
) -> pycolmap.Reconstruction:
    """pycolmap model: cameras 1 (main) and 2 (assistant), rig 1, one frame per registered
    station (frame_id = rank + 1), images named by image_id (image_id = image index + 1) with
    every observation of the image as a point2D (COLMAP pixel convention, +0.5 px), and one
    Point3D per target (id = its row in ``points`` + 1) whose track lists its track rows.

    ``target`` (M,) int64 is the ``points`` row of each track row ``rows`` (M,)."""
    rec = pycolmap.Reconstruction()
    colmap = rig_to_colmap(rig)
    for cam in CAMERAS:
        rec.add_camera(colmap.cameras[cam])
    rec.add_rig(colmap.rig)
    point2d_idx = np.zeros(len(views.code), dtype=np.int64)
    for fid, s in enumerate(sorted(poses), start=1):
        frame = pycolmap.Frame(
            frame_id=fid, rig_id=RIG_ID, rig_from_world=rigid_to_colmap(poses[s])
        )
        imgs = views.images_of(s)
        for k in imgs.tolist():
            frame.add_data_id(
                pycolmap.data_t(
                    sensor_id=camera_sensor(CAMERAS[int(views.image_camera[k])]), id=k + 1
                )
            )
        rec.add_frame(frame)
        for k in imgs.tolist():
            obs = np.flatnonzero(views.image == k)
            point2d_idx[obs] = np.arange(len(obs))
            image = pycolmap.Image(
                name=views.image_ids[k],
                keypoints=to_colmap_pixels(views.uv_px[obs]),
                camera_id=CAMERA_IDS[CAMERAS[int(views.image_camera[k])]],
                image_id=k + 1,
            )
            image.frame_id = fid
            rec.add_image(image)
        rec.register_frame(fid)
    for t in range(len(points)):
        sel = rows[target == t]
        if len(sel) < 2 or not np.isfinite(points[t]).all():
            continue
        track = pycolmap.Track()
        for r in sel.tolist():
            track.add_element(int(views.image[r]) + 1, int(point2d_idx[r]))
        rec.add_point3D_with_id(t + 1, pycolmap.Point3D(xyz=points[t], track=track))
    return rec
