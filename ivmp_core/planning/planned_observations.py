"""What a planned image would measure, without rendering: the targets it sees and their ellipses.

The measurability rules are the observation-level simulation's (`ObservationNoise`: border,
minor diameter, incidence). Used for the plan's network (`network_design`) and for the plate
campaign's dot sizes (`plate_campaign`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from ivmp_core.geometry.camera_model import CAMERAS, Rig, normalized_to_pixels
from ivmp_core.geometry.kinematics import invert
from ivmp_core.simulation.observations import ObservationNoise
from ivmp_core.simulation.scene import Scene


def planned_observations(
    scene: Scene, rig: Rig, world_from_rig: Mapping[int, np.ndarray], rules: ObservationNoise
) -> pd.DataFrame:
    """Every target a planned image would measure (no rendering, vectorised).

    The measurability rules are the observation-level simulation's (`ObservationNoise`:
    border, minor diameter, incidence); the image ellipse is the linearised projection of the
    dot (its semi-axes are the singular values of d(uv)/d(dot plane) times the radius), which
    differs from `render.ellipse_truth`'s exact conic by the perspective second order only.

    Returns:
        station_id, camera ('main'|'assistant'), point (index into the scene's targets)
        int64/str; semi_major_px, semi_minor_px, angle_deg float64.
    """
    cos_max = np.cos(np.radians(rules.max_incidence_deg))
    ids = sorted(world_from_rig)
    rig_from_world = np.stack([invert(np.asarray(world_from_rig[i], dtype=float)) for i in ids])
    n_t = len(scene.centre_mm)
    parts: dict[str, dict[str, np.ndarray]] = {}
    # All stations of one camera at once: (S, N) arrays, the per-station arithmetic unchanged.
    for cam in CAMERAS:
        intr = rig.intrinsics(cam)
        cfw = rig.cam_from_rig(cam) @ rig_from_world  # (S, 4, 4)
        r = cfw[:, :3, :3]
        # matmul per station as the one-station code had it (the same bits, not just close)
        rt = np.swapaxes(r, 1, 2)
        c = scene.centre_mm @ rt + cfw[:, None, :3, 3]
        n = scene.normal @ rt
        rng = np.linalg.norm(c, axis=2)
        cos_inc = -np.einsum("snj,snj->sn", c, n) / rng
        z_cam = c[:, :, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = c[:, :, :2] / z_cam[:, :, None]
        xy = xy.reshape(-1, 2)
        outside = (z_cam.reshape(-1) <= 0.0) | ~((xy**2).sum(axis=1) <= intr.max_field_r2)
        xy[outside] = np.nan
        uv = normalized_to_pixels(xy, intr).reshape(len(ids), n_t, 2)
        z = np.where(z_cam > 1.0, z_cam, np.nan)
        # d(x, y)/d(camera point) of the pinhole, then the dot's in-plane basis (radius r).
        e1 = scene.axis_x @ rt
        e2 = np.cross(n, e1)
        jac = np.zeros((*c.shape[:2], 2, 3))
        jac[..., 0, 0] = intr.fx_px / z
        jac[..., 0, 2] = -intr.fx_px * c[..., 0] / z**2
        jac[..., 1, 1] = intr.fy_px / z
        jac[..., 1, 2] = -intr.fy_px * c[..., 1] / z**2
        a = (
            np.einsum("snij,snjk->snik", jac, np.stack([e1, e2], 3))
            * scene.radius_mm[None, :, None, None]
        )
        a = np.nan_to_num(a)
        u_svd, s_svd, _ = np.linalg.svd(a)
        major, minor = s_svd[..., 0], s_svd[..., 1]
        b = rules.border_px
        with np.errstate(invalid="ignore"):
            seen = (
                (z_cam > 0)
                & (uv[..., 0] - major >= b)
                & (uv[..., 0] + major <= intr.width_px - 1 - b)
                & (uv[..., 1] - major >= b)
                & (uv[..., 1] + major <= intr.height_px - 1 - b)
                & (2.0 * minor >= rules.min_diameter_px)
                & (cos_inc >= cos_max)
            )
        angle = np.degrees(np.arctan2(u_svd[..., 1, 0], u_svd[..., 0, 0]))
        parts[cam] = dict(seen=seen, major=major, minor=minor, angle=angle)
    # Rows in station order, then camera (CAMERAS order), then target.
    seen_all = np.stack([parts[c]["seen"] for c in CAMERAS], 1)  # (S, 2, N)
    s_idx, c_idx, t_idx = np.nonzero(seen_all)

    def pick(key: str) -> np.ndarray:
        return np.stack([parts[c][key] for c in CAMERAS], 1)[s_idx, c_idx, t_idx]

    return pd.DataFrame(
        {
            "station_id": np.asarray(ids, dtype=np.int64)[s_idx],
            "camera": np.asarray(CAMERAS, dtype=object)[c_idx],
            "point": t_idx.astype(np.int64),
            "semi_major_px": pick("major"),
            "semi_minor_px": pick("minor"),
            "angle_deg": pick("angle"),
        }
    )
