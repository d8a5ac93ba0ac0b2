"""Coverage of a plan (paper section 3.1): which targets each planned image sees, and whether
every target is seen often enough from well enough apart.

A target counts as seen in an image when it projects inside the image (minus ``border_px``),
faces the camera within ``max_incidence_deg`` and lies within ``max_range_mm``. A plan is
rejected (`InputError`) unless every target is seen in at least ``min_images`` images from
``min_stations`` stations with a best intersection angle (largest angle between two of its
rays) of at least ``min_angle_deg``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig, project
from ivmp_core.geometry.kinematics import PlatformMount, invert, world_from_rig
from ivmp_core.simulation.scene import Scene

if TYPE_CHECKING:
    from ivmp_core.planning.path_plan import PlanParams


def view_visibility(
    scene: Scene, rig: Rig, rig_pose: np.ndarray, params: PlanParams
) -> dict[str, np.ndarray]:
    """Which targets each camera of the rig sees well from ``rig_pose`` (``world_from_rig``).

    Returns:
        {'main': bool (N,), 'assistant': bool (N,)} over the scene's targets.
    """
    out = {}
    cos_max = np.cos(np.radians(params.max_incidence_deg))
    for cam in CAMERAS:
        intr = rig.intrinsics(cam)
        cam_from_world = rig.cam_from_rig(cam) @ invert(rig_pose)
        uv, depth = project(scene.centre_mm, cam_from_world, intr)
        centre_w = invert(cam_from_world)[:3, 3]
        ray = centre_w - scene.centre_mm
        rng = np.linalg.norm(ray, axis=1)
        cos_inc = np.einsum("ij,ij->i", ray, scene.normal) / rng
        b = params.border_px
        with np.errstate(invalid="ignore"):
            inside = (
                (uv[:, 0] >= b)
                & (uv[:, 0] <= intr.width_px - 1 - b)
                & (uv[:, 1] >= b)
                & (uv[:, 1] <= intr.height_px - 1 - b)
            )
        out[cam] = inside & (depth > 0) & (cos_inc >= cos_max) & (rng <= params.max_range_mm)
    return out


def coverage_table(
    scene: Scene, rig: Rig, ordered: list[dict], mount: PlatformMount
) -> pd.DataFrame:
    """The ``coverage`` table of `plan_stations` (``covered`` still False) of the ordered station
    rows (each with its ``vis``: camera -> bool (N,) of `view_visibility`)."""
    n = len(scene.target_id)
    tgt, rays, sta, stp = [], [], [], []
    for si, r in enumerate(ordered):
        pose = world_from_rig(
            r["agv_x_mm"],
            r["agv_y_mm"],
            r["agv_heading_deg"],
            r["lift_mm"],
            r["yaw_deg"],
            r["pitch_deg"],
            r["roll_deg"],
            mount,
        )
        for cam in CAMERAS:
            centre = (pose @ invert(rig.cam_from_rig(cam)))[:3, 3]
            t = np.flatnonzero(r["vis"][cam])
            ray = centre - scene.centre_mm[t]
            tgt.append(t)
            rays.append(ray / np.linalg.norm(ray, axis=1, keepdims=True))
            sta.append(np.full(len(t), si))
            stp.append(np.full(len(t), r["stop_id"]))
    t_all = np.concatenate(tgt)
    ray_all = np.concatenate(rays)
    s_all, p_all = np.concatenate(sta), np.concatenate(stp)
    n_img = np.bincount(t_all, minlength=n).astype(np.int64)
    n_sta = np.bincount(np.unique(np.stack([t_all, s_all], 1), axis=0)[:, 0], minlength=n)
    n_stp = np.bincount(np.unique(np.stack([t_all, p_all], 1), axis=0)[:, 0], minlength=n)
    inc = np.degrees(
        np.arccos(np.clip(np.einsum("ij,ij->i", ray_all, scene.normal[t_all]), -1.0, 1.0))
    )
    min_inc = np.full(n, np.inf)
    np.minimum.at(min_inc, t_all, inc)
    min_inc[np.isinf(min_inc)] = np.nan
    best = np.zeros(n)
    order = np.argsort(t_all, kind="stable")
    bounds = np.searchsorted(t_all[order], np.arange(n + 1))
    for k in range(n):
        d = ray_all[order[bounds[k] : bounds[k + 1]]]
        if len(d) > 1:
            best[k] = np.degrees(np.arccos(np.clip((d @ d.T).min(), -1.0, 1.0)))
    return pd.DataFrame(
        {
            "target_id": scene.target_id.astype(np.int64),
            "kind": pd.array(scene.kind.astype(str), dtype=str),
            "n_images": n_img,
            "n_stations": n_sta.astype(np.int64),
            "n_stops": n_stp.astype(np.int64),
            "best_angle_deg": best,
            "min_incidence_deg": min_inc,
            "covered": np.zeros(n, dtype=bool),
        }
    )


def reject_if_uncovered(scene: Scene, cov: pd.DataFrame, params: PlanParams) -> None:
    """Set ``cov['covered']``; raise `InputError` naming the worst target unless all are."""
    ok = (
        (cov["n_images"] >= params.min_images)
        & (cov["n_stations"] >= params.min_stations)
        & (cov["best_angle_deg"] >= params.min_angle_deg)
    )
    cov["covered"] = ok.to_numpy()
    if ok.all():
        return
    bad = cov[~ok].sort_values(["n_images", "best_angle_deg"])
    w = bad.iloc[0]
    i = int(np.flatnonzero(scene.target_id == w["target_id"])[0])
    x, _, z = scene.centre_mm[i]
    raise InputError(
        f"plan cannot cover the antenna: {len(bad)} of {len(cov)} targets are seen in fewer than "
        f"{params.min_images} images from {params.min_stations} stations with a "
        f"{params.min_angle_deg:.0f} deg intersection angle; worst: target {int(w['target_id'])} at "
        f"x={x:.0f} z={z:.0f} mm with {int(w['n_images'])} images, {int(w['n_stations'])} stations, "
        f"{w['best_angle_deg']:.1f} deg"
    )
