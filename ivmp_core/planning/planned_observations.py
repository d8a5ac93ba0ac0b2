"""What a planned image would measure, without rendering: the targets it sees and their ellipses.

The measurability rules are the observation-level simulation's (`ObservationNoise`: border,
minor diameter, incidence). Used for the plan's network (`network_design`) and for the plate
campaign's dot sizes (`plate_campaign`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from ivmp_core.geometry.camera_model import CAMERAS, Rig, project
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
    out = []
    for station_id in sorted(world_from_rig):
        rig_from_world = invert(np.asarray(world_from_rig[station_id], dtype=float))
        for cam in CAMERAS:
            intr = rig.intrinsics(cam)
            cfw = rig.cam_from_rig(cam) @ rig_from_world
            r = cfw[:3, :3]
            c = scene.centre_mm @ r.T + cfw[:3, 3]
            n = scene.normal @ r.T
            rng = np.linalg.norm(c, axis=1)
            cos_inc = -np.einsum("ij,ij->i", c, n) / rng
            uv, depth = project(scene.centre_mm, cfw, intr)
            z = np.where(c[:, 2] > 1.0, c[:, 2], np.nan)
            # d(x, y)/d(camera point) of the pinhole, then the dot's in-plane basis (radius r).
            e1 = scene.axis_x @ r.T
            e2 = np.cross(n, e1)
            jac = np.zeros((len(c), 2, 3))
            jac[:, 0, 0] = intr.fx_px / z
            jac[:, 0, 2] = -intr.fx_px * c[:, 0] / z**2
            jac[:, 1, 1] = intr.fy_px / z
            jac[:, 1, 2] = -intr.fy_px * c[:, 1] / z**2
            a = (
                np.einsum("nij,njk->nik", jac, np.stack([e1, e2], 2))
                * scene.radius_mm[:, None, None]
            )
            a = np.nan_to_num(a)
            u_svd, s_svd, _ = np.linalg.svd(a)
            major, minor = s_svd[:, 0], s_svd[:, 1]
            b = rules.border_px
            with np.errstate(invalid="ignore"):
                seen = (
                    (depth > 0)
                    & (uv[:, 0] - major >= b)
                    & (uv[:, 0] + major <= intr.width_px - 1 - b)
                    & (uv[:, 1] - major >= b)
                    & (uv[:, 1] + major <= intr.height_px - 1 - b)
                    & (2.0 * minor >= rules.min_diameter_px)
                    & (cos_inc >= cos_max)
                )
            idx = np.flatnonzero(seen)
            out.append(
                pd.DataFrame(
                    {
                        "station_id": np.int64(station_id),
                        "camera": cam,
                        "point": idx.astype(np.int64),
                        "semi_major_px": major[idx],
                        "semi_minor_px": minor[idx],
                        "angle_deg": np.degrees(np.arctan2(u_svd[idx, 1, 0], u_svd[idx, 0, 0])),
                    }
                )
            )
    return pd.concat(out, ignore_index=True)
