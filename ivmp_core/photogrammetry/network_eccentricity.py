"""Eccentricity (perspective centre bias) of the targets' image points, from the network.

A target's measured image point is its ellipse centre, which is not the image of the target's
centre (`ivmp_core.targets.centre_bias`); the bundle adjustment models the latter. For the
default scene's targets (10-20 mm at 2.5 m, viewed 20-45 deg off their normal) the difference
is 0.01-0.08 px, systematic with the viewing direction: left in, it pulls the depth of every
point the same way and biases the flatness. Once the network is adjusted, everything the
prediction needs is known:

- the target's centre in each camera frame (points, poses, the rig offset);
- its normal: the least-squares plane of it and its `neighbours` nearest targets (the panel
  surface; the scale bars lie on it too). A neighbourhood that is not planar (plane RMS above
  `max_plane_rms_fraction` of its radius: an edge, a stand-off target) gets no correction,
  and is counted;
- its radius: measured, not assumed -- the median over its images of the measured semi-major
  axis over the one a 1 mm radius target would have there. Both sides as an ellipse fit sees
  them: the measured axis with the blur's inward shift of a curved edge added back
  (`blur_corrected_axes_px`: 5-6 % on a foreshortened 4 px dot), the unit one through the
  lens's distortion (`distorted_images_px`: 4-5 % smaller 700 px off-centre under the quick
  lens). Left out, both shrank the radius by 2-6 % with the dot's size and place in the image,
  so the correction (~ radius^2) missed 4-12 % of every bias; that remainder, a few
  thousandths of a pixel, bent a self-calibrated network along the panel by 25 um (rendered
  quick demo, bench/eccentricity_radius.py);
- the lens: intrinsics with distortion per camera (`centre_bias_px(..., dist)`).

The bias is then subtracted from the *measured* points and the adjustment steps again
(`bundle_adjustment` does this twice; the second pass changes the points by < 0.1 um).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ivmp_core.photogrammetry.network import Network, camera_points
from ivmp_core.targets.centre_bias import (
    blur_corrected_axes_px,
    centre_bias_px,
    distorted_images_px,
)


@dataclass(frozen=True)
class Eccentricity:
    """What `network_eccentricity` predicts.

    bias_px: (n, 2) ellipse centre minus projected centre per network observation, px (0 for
        targets without a correction).
    radius_mm: (P,) measured target radius per network point (nan when not corrected).
    normal: (P, 3) unit normal per point (world frame of the network).
    corrected: (P,) bool, False where the neighbourhood was not planar.
    """

    bias_px: np.ndarray
    radius_mm: np.ndarray
    normal: np.ndarray
    corrected: np.ndarray


def local_normals(
    points_mm: np.ndarray, neighbours: int = 8, max_plane_rms_fraction: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (P, 3) of each point's local plane and whether that plane is one (P,)."""
    x = np.asarray(points_mm, dtype=np.float64)
    k = min(neighbours + 1, len(x))
    if k < 3:
        return np.tile([0.0, 0.0, 1.0], (len(x), 1)), np.zeros(len(x), dtype=bool)
    dist, idx = cKDTree(x).query(x, k=k)
    nb = x[idx]  # (P, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    normal = vt[:, 2, :]
    plane_rms = s[:, 2] / np.sqrt(k)
    planar = plane_rms <= max_plane_rms_fraction * np.maximum(dist[:, -1], 1e-12)
    return normal, planar


def network_eccentricity(
    net: Network,
    semi_major_px: np.ndarray,
    neighbours: int = 8,
    max_plane_rms_fraction: float = 0.02,
    semi_minor_px: np.ndarray | None = None,
    edge_width_px: np.ndarray | None = None,
) -> Eccentricity:
    """Predict the eccentricity of every observation of ``net`` (see the module docstring).

    Args:
        net: the adjusted network (its ``uv`` are not used).
        semi_major_px: (n,) measured semi-major axis of each observation's ellipse, px.
        semi_minor_px, edge_width_px: (n,) its semi-minor axis and edge width, px: the blur
            correction of the measured axis (None: none).
        neighbours, max_plane_rms_fraction: the local-plane normal (module docstring).
    """
    normal, planar = local_normals(net.X, neighbours, max_plane_rms_fraction)
    _, pc, sensor_r = camera_points(net)
    rot = np.einsum("nij,njk->nik", sensor_r, net.R[net.frame])
    nc = np.einsum("nij,nj->ni", rot, normal[net.point])
    unit = np.zeros(len(pc))
    cams = []
    for cam in (0, 1):
        on = np.flatnonzero(net.camera == cam)
        fx, fy, cx, cy, *dist = net.intrinsics[cam]
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cams.append((on, k, np.asarray(dist)))
        if len(on):
            unit[on] = distorted_images_px(k, np.asarray(dist), pc[on], nc[on], 1.0)[1][:, 0]
    major = np.asarray(semi_major_px, dtype=np.float64)
    if semi_minor_px is not None:
        major = blur_corrected_axes_px(major, semi_minor_px, edge_width_px)[:, 0]
    ratio = major / unit
    radius = np.full(len(net.X), np.nan)
    order = np.argsort(net.point, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(net.point[order]) != 0])
    for seg in np.split(order, starts[1:]):
        good = ratio[seg][np.isfinite(ratio[seg]) & (ratio[seg] > 0)]
        if len(good):
            radius[net.point[seg[0]]] = float(np.median(good))
    corrected = planar & np.isfinite(radius)
    bias = np.zeros((len(pc), 2))
    for on, k, dist in cams:
        sel = on[corrected[net.point[on]]]
        if len(sel):
            bias[sel] = centre_bias_px(k, pc[sel], nc[sel], radius[net.point[sel]], dist)
    return Eccentricity(bias, np.where(corrected, radius, np.nan), normal, corrected)
