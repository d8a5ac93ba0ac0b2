"""The antenna frame: the datum the adjusted points, poses and covariances are reported in.

Definition (from the adjusted panel targets alone, so it needs no surveyed reference marks):

- origin: the centroid of the panel targets (bar ends excluded);
- z: the unit normal of the least-squares plane through the panel targets, pointing to the
  side the cameras looked from (towards the platform);
- x: the panel's long axis, i.e. the in-plane direction of largest spread of the targets
  (first principal axis of their projections on the plane), signed to agree with the cameras'
  mean image x axis (u, "to the right" as seen from the platform);
- y = z cross x (right-handed; "up" when the cameras were not rolled).

It is a rigid transform (no scale) applied after the adjustment; lengths, flatness and the
inner-constraint covariance are unchanged by it up to the rotation of the covariance blocks.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.errors import InputError

DATUM_DESCRIPTION = (
    "antenna frame: origin = centroid of the panel targets; z = least-squares plane normal "
    "towards the cameras; x = in-plane long axis of the targets, signed along the cameras' "
    "mean image x axis; y = z cross x; mm"
)


def antenna_from_world(
    panel_mm: np.ndarray, camera_centres_mm: np.ndarray, camera_x_axes: np.ndarray
) -> np.ndarray:
    """4x4 float64 rigid ``antenna_from_world`` for the definition in the module docstring.

    Args:
        panel_mm: (K, 3) adjusted panel target positions, world (adjustment) frame, K >= 3.
        camera_centres_mm: (F, 3) rig (main camera) centres in the same frame.
        camera_x_axes: (F, 3) the main camera's x axis in the same frame (rows of R^T e_x).
    """
    p = np.asarray(panel_mm, dtype=float).reshape(-1, 3)
    if len(p) < 3:
        raise InputError(f"the antenna datum needs >= 3 panel targets, got {len(p)}")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise InputError("the panel targets are collinear; the antenna plane is undefined")
    z = vt[2]
    if np.dot(np.asarray(camera_centres_mm, dtype=float).mean(axis=0) - c, z) < 0:
        z = -z
    x = vt[0] - np.dot(vt[0], z) * z
    x /= np.linalg.norm(x)
    if np.dot(np.asarray(camera_x_axes, dtype=float).mean(axis=0), x) < 0:
        x = -x
    y = np.cross(z, x)
    rot = np.stack([x, y, z])  # rows: antenna axes in world coordinates
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ c
    return out
