"""From parsed AICON files to indexed `NetworkData`, and restriction to the oriented part."""

from __future__ import annotations

import numpy as np

from ivmp_core.photogrammetry.aicon_format import Distance, ImagePoints
from ivmp_core.photogrammetry.free_network import NetworkData


def build_network_data(
    obs: ImagePoints, distances: list[Distance], exclude_points: tuple[int, ...] = ()
) -> tuple[NetworkData, np.ndarray]:
    """Index image points and distances; returns (data, rows of ``obs`` used (n,) int).

    ``exclude_points``: point numbers left out of the adjustment (with their distances).
    """
    keep = ~np.isin(obs.point_id, np.array(exclude_points, dtype=np.int64))
    rows = np.flatnonzero(keep)
    image_ids, image_index = np.unique(obs.image_id[rows], return_inverse=True)
    point_ids, point_index = np.unique(obs.point_id[rows], return_inverse=True)
    pairs = [
        d
        for d in distances
        if d.point_a in set(point_ids.tolist()) and d.point_b in set(point_ids.tolist())
    ]
    data = NetworkData(
        image_ids=image_ids,
        point_ids=point_ids,
        image_index=image_index,
        point_index=point_index,
        xy_mm=obs.xy_mm[rows],
        distance_points=np.array(
            [
                [np.searchsorted(point_ids, d.point_a), np.searchsorted(point_ids, d.point_b)]
                for d in pairs
            ],
            dtype=int,
        ).reshape(-1, 2),
        distance_mm=np.array([d.length_mm for d in pairs], dtype=float),
        distance_sigma_mm=np.array([d.sigma_mm for d in pairs], dtype=float),
    )
    return data, rows


def restrict_network(
    data: NetworkData, poses: np.ndarray, points: np.ndarray
) -> tuple[NetworkData, np.ndarray, np.ndarray, np.ndarray]:
    """Keep the oriented images (finite pose) and triangulated points seen in two of them.

    Returns (data, poses, points, kept observation rows (n',) int into ``data``).
    """
    img_ok = np.isfinite(poses).all(axis=1)
    pt_ok = np.isfinite(points).all(axis=1)
    obs_ok = img_ok[data.image_index] & pt_ok[data.point_index]
    counts = np.bincount(data.point_index[obs_ok], minlength=len(points))
    pt_ok &= counts >= 2
    obs_ok &= pt_ok[data.point_index]
    img_ok &= np.bincount(data.image_index[obs_ok], minlength=len(poses)) > 0
    new_img = np.cumsum(img_ok) - 1
    new_pt = np.cumsum(pt_ok) - 1
    rows = np.flatnonzero(obs_ok)
    dist_ok = (
        pt_ok[data.distance_points].all(axis=1) if len(data.distance_mm) else np.zeros(0, bool)
    )
    sub = NetworkData(
        image_ids=data.image_ids[img_ok],
        point_ids=data.point_ids[pt_ok],
        image_index=new_img[data.image_index[rows]],
        point_index=new_pt[data.point_index[rows]],
        xy_mm=data.xy_mm[rows],
        distance_points=new_pt[data.distance_points[dist_ok]].reshape(-1, 2),
        distance_mm=data.distance_mm[dist_ok],
        distance_sigma_mm=data.distance_sigma_mm[dist_ok],
        sigma_xy_mm=None if data.sigma_xy_mm is None else data.sigma_xy_mm[rows],
    )
    return sub, poses[img_ok], points[pt_ok], rows
