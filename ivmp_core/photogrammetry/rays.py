"""Observations as rays of the calibrated rig: bearings, multi-ray triangulation, reprojection.

Shared by station registration and uncoded-target matching. Every observation row becomes an
undistorted normalised image point of its camera (our pinhole + Brown model), so the geometry
below is that of ideal pinhole cameras; pixel residuals go back through the full model.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import (
    CAMERAS,
    CameraIntrinsics,
    Rig,
    normalized_to_pixels,
    pixels_to_normalized,
)

UNCODED = -1
Poses = dict[int, np.ndarray]  # station_id -> rig_from_world (4x4, mm)


@dataclass(frozen=True)
class Views:
    """The observation table prepared for geometry (N observation rows, I images).

    ``obs_index`` (N,) int64 row position in the observations table; ``image`` (N,) int64
    index into ``image_ids``; ``code`` (N,) int64 code id or `UNCODED`; ``uv_px`` (N, 2)
    float64 px (first pixel centre (0, 0)); ``xy`` (N, 2) float64 undistorted normalised
    coordinates of the image's camera; ``sigma_px`` (N,) float64. Per image:
    ``image_ids`` str, ``image_station`` (I,) int64, ``image_camera`` (I,) int64 index into
    `CAMERAS`. ``stations`` (S,) int64 sorted station ids.
    """

    obs_index: np.ndarray
    image: np.ndarray
    code: np.ndarray
    uv_px: np.ndarray
    xy: np.ndarray
    sigma_px: np.ndarray
    image_ids: tuple[str, ...]
    image_station: np.ndarray
    image_camera: np.ndarray
    stations: np.ndarray

    @property
    def station(self) -> np.ndarray:
        """(N,) int64 station id of each observation."""
        return self.image_station[self.image]

    @property
    def camera(self) -> np.ndarray:
        """(N,) int64 camera index (0 main, 1 assistant) of each observation."""
        return self.image_camera[self.image]

    def images_of(self, station_id: int) -> np.ndarray:
        """Image indices (main first) of a station."""
        return np.flatnonzero(self.image_station == station_id)


def prepare_views(
    observations: pd.DataFrame, images: pd.DataFrame, rig: Rig, default_sigma_px: float
) -> Views:
    """Check the tables against each other and the rig; bearings for every observation.

    Raises InputError naming the problem: missing columns, unknown images or cameras,
    non-finite centres, image sizes that are not the rig's.
    """
    for name, table, cols in (
        ("observations", observations, ("image_id", "u_px", "v_px", "code_id")),
        ("images", images, ("image_id", "station_id", "camera")),
    ):
        missing = [c for c in cols if c not in table.columns]
        if missing:
            raise InputError(f"{name} table lacks column(s) {', '.join(missing)}")
    if len(observations) == 0:
        raise InputError("no observations to reconstruct from")
    imgs = images.copy()
    imgs["image_id"] = imgs["image_id"].astype(str)
    if imgs["image_id"].duplicated().any():
        dup = imgs.loc[imgs["image_id"].duplicated(), "image_id"].iloc[0]
        raise InputError(f"images table lists image {dup!r} twice")
    bad_cam = sorted(set(imgs["camera"]) - set(CAMERAS))
    if bad_cam:
        raise InputError(f"images table has unknown camera(s) {bad_cam}; expected {CAMERAS}")
    _check_sizes(imgs, rig)
    imgs["_cam"] = imgs["camera"].map({c: i for i, c in enumerate(CAMERAS)}).astype(np.int64)
    imgs = imgs.sort_values(["station_id", "_cam"], kind="stable").reset_index(drop=True)
    if imgs.duplicated(["station_id", "camera"]).any():
        raise InputError("images table has two images of one camera at one station")
    position = {iid: k for k, iid in enumerate(imgs["image_id"])}
    image_of_obs = observations["image_id"].astype(str).map(position)
    if image_of_obs.isna().any():
        unknown = observations["image_id"][image_of_obs.isna()].iloc[0]
        raise InputError(f"observation of image {unknown!r}, which the images table lacks")
    image = image_of_obs.to_numpy(dtype=np.int64)
    uv = observations[["u_px", "v_px"]].to_numpy(dtype=float)
    if not np.isfinite(uv).all():
        raise InputError("observations contain non-finite u_px/v_px")
    code = observations["code_id"].astype("Int64").fillna(UNCODED).to_numpy(dtype=np.int64)
    code[code <= 0] = UNCODED  # codes start at 1; 0 is what some tools write for "no code"
    if "sigma_px" in observations.columns:
        sigma = observations["sigma_px"].to_numpy(dtype=float, na_value=np.nan)
        sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, default_sigma_px)
    else:
        sigma = np.full(len(uv), default_sigma_px)
    cam = imgs["_cam"].to_numpy()
    xy = np.empty_like(uv)
    for k, cam_name in enumerate(CAMERAS):
        sel = cam[image] == k
        xy[sel] = pixels_to_normalized(uv[sel], rig.intrinsics(cam_name))
    return Views(
        obs_index=np.arange(len(uv), dtype=np.int64),
        image=image,
        code=code,
        uv_px=uv,
        xy=xy,
        sigma_px=sigma,
        image_ids=tuple(imgs["image_id"]),
        image_station=imgs["station_id"].to_numpy(dtype=np.int64),
        image_camera=cam,
        stations=np.unique(imgs["station_id"].to_numpy(dtype=np.int64)),
    )


def _check_sizes(imgs: pd.DataFrame, rig: Rig) -> None:
    """A calibration from another camera (or binning) shows first in the image size."""
    if not {"width_px", "height_px"} <= set(imgs.columns):
        return
    for cam_name in CAMERAS:
        intr = rig.intrinsics(cam_name)
        sel = imgs[imgs["camera"] == cam_name]
        bad = sel[(sel["width_px"] != intr.width_px) | (sel["height_px"] != intr.height_px)]
        if len(bad):
            row = bad.iloc[0]
            raise InputError(
                f"rig does not fit the images: image {row['image_id']} is "
                f"{int(row['width_px'])} x {int(row['height_px'])} px but the calibration's "
                f"{cam_name} camera is {intr.width_px} x {intr.height_px} px"
            )


@lru_cache(maxsize=16)
def _field_r2(camera: CameraIntrinsics) -> float:
    return camera.max_field_r2


def project_px(
    points: np.ndarray, cam_from_world: np.ndarray, camera: CameraIntrinsics
) -> np.ndarray:
    """`ivmp_core.geometry.camera_model.project` without the depth, with the camera's field
    limit computed once (it undistorts the corners, the bulk of a call's time)."""
    pc = (
        np.asarray(points, dtype=float).reshape(-1, 3) @ cam_from_world[:3, :3].T
        + cam_from_world[:3, 3]
    )
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[:, :2] / z[:, None]
    xy[(z <= 0.0) | ~((xy**2).sum(axis=1) <= _field_r2(camera))] = np.nan
    return normalized_to_pixels(xy, camera)


def cams_from_world(views: Views, rig: Rig, poses: Poses) -> dict[int, np.ndarray]:
    """image index -> cam_from_world (4x4) for every image of a registered station."""
    out = {}
    for k, (station, cam) in enumerate(zip(views.image_station, views.image_camera, strict=True)):
        if int(station) in poses:
            out[k] = rig.cam_from_rig(CAMERAS[int(cam)]) @ poses[int(station)]
    return out


def world_rays(
    views: Views, rows: np.ndarray, cam_from_world: dict[int, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres (M, 3) mm and unit directions (M, 3) in the world of observation rows."""
    img = views.image[rows]
    keys, idx = np.unique(img, return_inverse=True)
    if len(keys) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rot = np.stack([cam_from_world[int(k)][:3, :3] for k in keys])  # cam_from_world
    t = np.stack([cam_from_world[int(k)][:3, 3] for k in keys])
    centre = -np.einsum("kji,kj->ki", rot, t)
    h = np.column_stack([views.xy[rows], np.ones(len(rows))])
    d = np.einsum("mji,mj->mi", rot[idx], h)
    return centre[idx], d / np.linalg.norm(d, axis=1, keepdims=True)


def triangulate(
    centres: np.ndarray, dirs: np.ndarray, group: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection (midpoint) of rays grouped by point.

    Args:
        centres, dirs: (M, 3) ray origins (mm) and unit directions.
        group: (M,) int64 point index in [0, n_groups) of each ray.
    Returns:
        points (G, 3) float64 mm (NaN for fewer than two rays or parallel rays) and the
        largest angle between a ray and the mean ray direction (G,) deg, doubled (the spread).
    """
    proj = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
    a = np.zeros((n_groups, 3, 3))
    b = np.zeros((n_groups, 3))
    np.add.at(a, group, proj)
    np.add.at(b, group, np.einsum("mij,mj->mi", proj, centres))
    count = np.bincount(group, minlength=n_groups)
    ok = (count >= 2) & (np.abs(np.linalg.det(a)) > 1e-12)
    points = np.full((n_groups, 3), np.nan)
    if ok.any():
        points[ok] = np.linalg.solve(a[ok], b[ok][:, :, None])[:, :, 0]
    mean = np.zeros((n_groups, 3))
    np.add.at(mean, group, dirs)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    cosang = np.clip(np.einsum("mi,mi->m", dirs, mean[group]), -1.0, 1.0)
    spread = np.zeros(n_groups)
    np.maximum.at(spread, group, np.degrees(np.arccos(cosang)))
    return points, 2.0 * spread


@dataclass(frozen=True)
class Triangulated:
    """`triangulate_robust` result: ``points`` (G, 3) mm, ``ok`` (G,) bool (two or more rays
    spanning the minimum angle), ``kept`` (M,) bool rows still in their group, ``residual_px``
    (M,) float64 of every row against its group's final point (inf where not ok)."""

    points: np.ndarray
    ok: np.ndarray
    kept: np.ndarray
    residual_px: np.ndarray


def triangulate_robust(
    views: Views,
    rows: np.ndarray,
    group: np.ndarray,
    n_groups: int,
    rig: Rig,
    cam_from_world: dict[int, np.ndarray],
    limit_px: float,
    min_angle_deg: float,
) -> Triangulated:
    """Triangulate rows grouped by point, dropping each group's worst row while it is above
    ``limit_px`` (one per group per round): a single gross ray, a misread code, pulls a
    midpoint far enough to push good rays over any limit, so rejecting all offenders at
    once would throw the good ones out with it. Groups that cannot be triangulated keep
    their rows."""
    kept = np.ones(len(rows), dtype=bool)
    for _ in range(len(rows) + 1):
        idx = np.flatnonzero(kept)
        centres, dirs = world_rays(views, rows[idx], cam_from_world)
        pts, spread = triangulate(centres, dirs, group[idx], n_groups)
        ok = np.isfinite(pts).all(axis=1) & (spread >= min_angle_deg)
        err = np.full(len(rows), np.inf)
        on = ok[group]
        err[on] = np.linalg.norm(
            reprojection_px(views, rows[on], pts[group[on]], rig, cam_from_world), axis=1
        )
        err[on & ~np.isfinite(err)] = np.inf
        bad = kept & on & ~(err <= limit_px)
        if not bad.any():
            return Triangulated(pts, ok, kept, err)
        worst = np.full(n_groups, -1.0)
        np.maximum.at(worst, group[bad], np.where(np.isfinite(err[bad]), err[bad], 1e300))
        drop = bad & (np.where(np.isfinite(err), err, 1e300) >= worst[group])
        kept[drop] = False
    return Triangulated(pts, ok, kept, err)


def reprojection_px(
    views: Views,
    rows: np.ndarray,
    points: np.ndarray,
    rig: Rig,
    cam_from_world: dict[int, np.ndarray],
) -> np.ndarray:
    """(M, 2) float64 px residual (observed - projected) of rows against points (M, 3) mm;
    NaN where a point is behind the camera or outside the distortion model's field."""
    out = np.full((len(rows), 2), np.nan)
    img = views.image[rows]
    for k in np.unique(img):
        sel = img == k
        cam = CAMERAS[int(views.image_camera[k])]
        uv = project_px(points[sel], cam_from_world[int(k)], rig.intrinsics(cam))
        out[sel] = views.uv_px[rows[sel]] - uv
    return out


def epipolar_distance_px(xy_main: np.ndarray, xy_assistant: np.ndarray, rig: Rig) -> np.ndarray:
    """(M, A) float64 distances (assistant px, ideal camera) of each assistant point from the
    epipolar line of each main point; inputs are undistorted normalised (M, 2) and (A, 2)."""
    r = np.asarray(rig.R, dtype=float)
    t = np.asarray(rig.t_mm, dtype=float)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    lines = np.column_stack([xy_main, np.ones(len(xy_main))]) @ (tx @ r).T  # (M, 3)
    ha = np.column_stack([xy_assistant, np.ones(len(xy_assistant))])
    num = np.abs(lines @ ha.T)
    return num / np.hypot(lines[:, 0], lines[:, 1])[:, None] * rig.assistant.fx_px


@dataclass(frozen=True)
class ProjectionMatches:
    """Observation rows matched to points by projection: ``rows`` (K,) int64 with their
    ``point_ids`` (K,) int64; ``ambiguous_rows`` (A,) rows within the tolerance of two or more
    points, with the two nearest in ``ambiguous_candidates`` (A, 2) int64; ``crowded_rows``
    (B,) rows that share the tolerance of one point's projection (``crowded_point`` (B,))
    with another row (both are left unmatched)."""

    rows: np.ndarray
    point_ids: np.ndarray
    ambiguous_rows: np.ndarray
    ambiguous_candidates: np.ndarray
    crowded_rows: np.ndarray
    crowded_point: np.ndarray


def match_projections(
    views: Views,
    rig: Rig,
    cam_from_world: dict[int, np.ndarray],
    allowed: np.ndarray,
    points: np.ndarray,
    tolerance_px: float,
    *,
    mutual: bool = True,
    skip_station: np.ndarray | None = None,
) -> ProjectionMatches:
    """Match points (P, 3) mm to observation rows (``allowed`` (N,) bool) in every image of
    ``cam_from_world``: a point takes the nearest observation within ``tolerance_px`` when no
    second one is within it; with ``mutual`` the observation must also have no second point
    within it (else it is reported ambiguous). ``skip_station`` (P,) int64: a point is not
    looked for in the images of that station (where it was made)."""
    rows_out, pids_out, amb_rows, amb_cand, crowd_rows, crowd_pts = [], [], [], [], [], []
    for k in sorted(cam_from_world):
        rows = np.flatnonzero(allowed & (views.image == k))
        if len(rows) == 0 or len(points) == 0:
            continue
        cam = CAMERAS[int(views.image_camera[k])]
        proj = project_px(points, cam_from_world[k], rig.intrinsics(cam))
        fin = np.isfinite(proj).all(axis=1)
        if skip_station is not None:
            fin &= skip_station != views.image_station[k]
        pid = np.flatnonzero(fin)
        if len(pid) == 0:
            continue
        dist, idx = cKDTree(views.uv_px[rows]).query(
            proj[pid], k=2, distance_upper_bound=tolerance_px
        )
        hit = (dist[:, 0] <= tolerance_px) & ~(dist[:, 1] <= tolerance_px)
        p_hit, o_hit = pid[hit], idx[hit, 0]
        if mutual and len(pid) > 1:
            d_o, i_o = cKDTree(proj[pid]).query(
                views.uv_px[rows], k=2, distance_upper_bound=tolerance_px
            )
            crowded = d_o[:, 1] <= tolerance_px
            keep = ~crowded[o_hit]
            p_hit, o_hit = p_hit[keep], o_hit[keep]
            amb_rows.append(rows[crowded])
            amb_cand.append(pid[i_o[crowded]])
            two = dist[:, 1] <= tolerance_px
            crowd_rows.append(rows[idx[two].ravel()])
            crowd_pts.append(np.repeat(pid[two], 2))
        rows_out.append(rows[o_hit])
        pids_out.append(p_hit)
    cat = np.concatenate
    return ProjectionMatches(
        rows=cat(rows_out) if rows_out else np.zeros(0, np.int64),
        point_ids=cat(pids_out) if pids_out else np.zeros(0, np.int64),
        ambiguous_rows=cat(amb_rows) if amb_rows else np.zeros(0, np.int64),
        ambiguous_candidates=cat(amb_cand) if amb_cand else np.zeros((0, 2), np.int64),
        crowded_rows=cat(crowd_rows) if crowd_rows else np.zeros(0, np.int64),
        crowded_point=cat(crowd_pts) if crowd_pts else np.zeros(0, np.int64),
    )
