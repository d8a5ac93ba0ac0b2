"""Orientation from scratch of a numbered single-camera network: the adjustment's initial values.

No orientation is given, only numbered image points: a two-view start (essential matrix and
relative orientation, OpenCV's five-point RANSAC and pose recovery), resection of further images
(OpenCV's PnP RANSAC + Levenberg-Marquardt refinement), multi-view triangulation, repeated until
no image has enough triangulated points. The image points are first corrected with the `.ior`'s
camera (`reduced_from_measured`). The scale is set from the distances when there are any.
Images that cannot be oriented are listed with why.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.params import Params
from ivmp_core.photogrammetry.free_network import NetworkData
from ivmp_core.photogrammetry.photogrammetric_camera import (
    PhotogrammetricCamera,
    angles_from_rotation,
    reduced_from_measured,
    rotation_from_angles,
)

# camera frame of OpenCV (x right, y down, looking along +z) from AICON's (x right, y up, -z)
_CV_FROM_AICON = np.diag([1.0, -1.0, -1.0])


class NetworkStartParams(Params):
    """Thresholds of the orientation from scratch (normalised image units = mm / |c|)."""

    min_common_points: int = Field(default=8, ge=5)  # for the two-view start
    min_shared_points: int = Field(default=5, ge=2)  # connectivity: five-point relative orientation
    min_resection_points: int = Field(
        default=5, ge=4
    )  # five points: redundancy 4 (AICON: image 48)
    ransac_threshold: float = Field(default=2e-4, gt=0.0)  # ~6 um at c = 29 mm
    start_candidates: int = Field(default=15, ge=1)
    seed: int = 0


@dataclass(frozen=True)
class NetworkStart:
    """Initial values: ``poses`` (m, 6) X0, Y0, Z0 mm, omega, phi, kappa rad (NaN: not
    oriented), ``points`` (p, 3) mm (NaN: not triangulated), ``left_out``: (image no., why)."""

    poses: np.ndarray
    points: np.ndarray
    left_out: tuple[tuple[int, str], ...]
    start_pair: tuple[int, int]


def check_connected(data: NetworkData, name: str, min_common: int) -> None:
    """Raise when the images fall into groups that share fewer than ``min_common`` points."""
    m, p = len(data.image_ids), len(data.point_ids)
    inc = scipy.sparse.csr_matrix(
        (np.ones(len(data.image_index)), (data.image_index, data.point_index)), shape=(m, p)
    )
    common = (inc @ inc.T).tocoo()
    keep = (common.data >= min_common) & (common.row != common.col)
    graph = scipy.sparse.coo_matrix(
        (common.data[keep], (common.row[keep], common.col[keep])), shape=(m, m)
    )
    n_comp, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    if n_comp > 1:
        groups = [data.image_ids[label == k] for k in range(n_comp)]
        groups.sort(key=len, reverse=True)
        shown = "; ".join(f"images {_ranges(g)}" for g in groups[:3])
        raise InputError(
            f"{name}: network is disconnected into {n_comp} groups sharing fewer than "
            f"{min_common} points: {shown}"
        )


def _ranges(ids: np.ndarray) -> str:
    ids = np.sort(ids)
    text = ",".join(str(i) for i in ids[:8])
    return text + (f",... ({len(ids)})" if len(ids) > 8 else "")


def _cv_pose(rot_cv: np.ndarray, t_cv: np.ndarray) -> np.ndarray:
    """OpenCV cam_from_world (R, t) -> AICON pose (X0, Y0, Z0, omega, phi, kappa)."""
    rot = rot_cv.T @ _CV_FROM_AICON  # R (camera axes in world): R^T = F R_cv
    centre = -rot_cv.T @ t_cv.ravel()
    return np.concatenate([centre, angles_from_rotation(rot[None])[0]])


def _triangulate(rays_world: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Least-squares intersection of rays [(centre (3,), unit direction (3,))] -> (3,)."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in rays_world:
        proj = np.eye(3) - np.outer(d, d)
        a += proj
        b += proj @ c
    return np.linalg.solve(a, b)


def orient_network(
    data: NetworkData,
    camera: PhotogrammetricCamera,
    params: NetworkStartParams | None = None,
    progress=None,
) -> NetworkStart:
    """Initial poses and points for `adjust_free_network` from the numbered image points."""
    params = params or NetworkStartParams()
    m, p = len(data.image_ids), len(data.point_ids)
    red = reduced_from_measured(camera, data.xy_mm)
    norm = red / -camera.value("c")
    cv_xy = np.stack([norm[:, 0], -norm[:, 1]], axis=1)  # OpenCV's normalised image coordinates
    obs_of_image = [np.flatnonzero(data.image_index == i) for i in range(m)]
    lookup = {
        (int(i), int(q)): k
        for k, (i, q) in enumerate(zip(data.image_index, data.point_index, strict=True))
    }
    cv2.setRNGSeed(params.seed)
    eye = np.eye(3)
    rot_cv: list[np.ndarray | None] = [None] * m
    t_cv: list[np.ndarray | None] = [None] * m
    points = np.full((p, 3), np.nan)

    inc = scipy.sparse.csr_matrix(
        (np.ones(len(data.image_index)), (data.image_index, data.point_index)), shape=(m, p)
    )
    common = (inc @ inc.T).toarray()
    np.fill_diagonal(common, 0)
    order = np.dstack(np.unravel_index(np.argsort(-common, axis=None), common.shape))[0]
    best = None
    tried = 0
    for i, j in order:
        if i >= j:
            continue
        if common[i, j] < params.min_common_points or tried >= params.start_candidates:
            break
        tried += 1
        shared = np.intersect1d(
            data.point_index[obs_of_image[i]], data.point_index[obs_of_image[j]]
        )
        a = cv_xy[[lookup[(i, q)] for q in shared]]
        b = cv_xy[[lookup[(j, q)] for q in shared]]
        e, mask = cv2.findEssentialMat(
            a, b, eye, method=cv2.RANSAC, prob=0.999, threshold=params.ransac_threshold
        )
        if e is None or e.shape != (3, 3):
            continue
        n_in, r, t, mask = cv2.recoverPose(e, a, b, eye, mask=mask)
        if n_in < params.min_common_points:
            continue
        da = np.column_stack([a, np.ones(len(a))])
        db = (r.T @ np.column_stack([b, np.ones(len(b))]).T).T
        cosang = np.sum(da * db, 1) / np.linalg.norm(da, axis=1) / np.linalg.norm(db, axis=1)
        angle = np.median(np.arccos(np.clip(cosang, -1, 1)))
        score = n_in * np.sin(angle)
        if best is None or score > best[0]:
            best = (score, i, j, r, t)
    if best is None:
        raise InputError("no image pair with enough common points for a relative orientation")
    _, i0, j0, r, t = best
    rot_cv[i0], t_cv[i0] = np.eye(3), np.zeros(3)
    rot_cv[j0], t_cv[j0] = r, t.ravel()
    if progress:
        progress(f"orient: start pair images {data.image_ids[i0]} and {data.image_ids[j0]}")
    _triangulate_new(data, cv_xy, rot_cv, t_cv, points, obs_of_image)
    left_out: list[tuple[int, str]] = []
    while True:
        pending = [k for k in range(m) if rot_cv[k] is None]
        if not pending:
            break
        known = [
            int(np.isfinite(points[data.point_index[obs_of_image[k]], 0]).sum()) for k in pending
        ]
        k = pending[int(np.argmax(known))]
        if max(known) < params.min_resection_points:
            for kk, nk in zip(pending, known, strict=True):
                left_out.append(
                    (
                        int(data.image_ids[kk]),
                        f"only {nk} of its points could be triangulated "
                        f"({params.min_resection_points} needed for a resection)",
                    )
                )
            break
        obs = obs_of_image[k]
        obs = obs[np.isfinite(points[data.point_index[obs], 0])]
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points[data.point_index[obs]],
            cv_xy[obs],
            eye,
            None,
            reprojectionError=params.ransac_threshold * 5,
            iterationsCount=200,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < params.min_resection_points:
            left_out.append(
                (int(data.image_ids[k]), "resection failed (PnP RANSAC found no consistent pose)")
            )
            rot_cv[k] = np.full((3, 3), np.nan)
            continue
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(
            points[data.point_index[obs[inl]]], cv_xy[obs[inl]], eye, None, rvec, tvec
        )
        rot_cv[k], t_cv[k] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        _triangulate_new(data, cv_xy, rot_cv, t_cv, points, obs_of_image)
    poses = np.full((m, 6), np.nan)
    for k in range(m):
        rk, tk = rot_cv[k], t_cv[k]
        if rk is not None and tk is not None and np.isfinite(rk).all():
            poses[k] = _cv_pose(rk, tk)
    _apply_scale(data, poses, points)
    _to_object_frame(poses, points)
    if progress:
        progress(f"orient: {int(np.isfinite(poses[:, 0]).sum())} of {m} images oriented")
    return NetworkStart(
        poses, points, tuple(left_out), (int(data.image_ids[i0]), int(data.image_ids[j0]))
    )


def _triangulate_new(data, cv_xy, rot_cv, t_cv, points, obs_of_image):
    oriented = [
        k for k in range(len(rot_cv)) if rot_cv[k] is not None and np.isfinite(rot_cv[k]).all()
    ]
    on = np.zeros(len(rot_cv), dtype=bool)
    on[oriented] = True
    sel = on[data.image_index] & ~np.isfinite(points[data.point_index, 0])
    for q in np.unique(data.point_index[sel]):
        obs = np.flatnonzero((data.point_index == q) & on[data.image_index])
        if len(obs) < 2:
            continue
        rays = []
        for o in obs:
            k = data.image_index[o]
            centre = -rot_cv[k].T @ t_cv[k]
            d = rot_cv[k].T @ np.array([cv_xy[o, 0], cv_xy[o, 1], 1.0])
            rays.append((centre, d / np.linalg.norm(d)))
        x = _triangulate(rays)
        depth_ok = all(
            ((rot_cv[data.image_index[o]] @ x) + t_cv[data.image_index[o]])[2] > 0 for o in obs
        )
        if depth_ok:
            points[q] = x


def _apply_scale(data: NetworkData, poses: np.ndarray, points: np.ndarray) -> None:
    """Scale the start to the distances' nominal lengths (mean ratio), about the origin."""
    if len(data.distance_mm) == 0:
        return
    a, b = data.distance_points[:, 0], data.distance_points[:, 1]
    length = np.linalg.norm(points[b] - points[a], axis=1)
    ok = np.isfinite(length) & (length > 0)
    if not ok.any():
        return
    s = float(np.mean(data.distance_mm[ok] / length[ok]))
    points *= s
    poses[:, :3] *= s


def _to_object_frame(poses: np.ndarray, points: np.ndarray) -> None:
    """Move the start into the object's own frame, in place: origin at the points' centroid,
    x/y along their largest/second extent, z their normal towards the cameras (right-handed).
    The inner constraints keep this frame through the adjustment."""
    ok = np.isfinite(points).all(axis=1)
    if ok.sum() < 3:
        return
    centroid = points[ok].mean(axis=0)
    _, _, vt = np.linalg.svd(points[ok] - centroid)
    axes = vt.copy()  # rows: x, y, z of the object frame in the start frame
    cams = np.isfinite(poses).all(axis=1)
    if cams.any() and np.mean((poses[cams, :3] - centroid) @ axes[2]) < 0:
        axes[2] *= -1
    if np.linalg.det(axes) < 0:
        axes[1] *= -1
    points[:] = (points - centroid) @ axes.T
    rot = rotation_from_angles(poses[cams, 3:])
    poses[cams, :3] = (poses[cams, :3] - centroid) @ axes.T
    poses[cams, 3:] = angles_from_rotation(axes @ rot)
