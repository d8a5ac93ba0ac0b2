"""Stages `network_orient` (reconstruct) and `network_adjust` of an imported target network.

`network_orient` reads `network_import`'s tables, checks them (unknown camera, points seen once,
distances to unknown points, a disconnected network) and orients the network from scratch:
`start_poses.parquet` (NETWORK_POSES; images left out with why), `start_points.parquet`
(POINTS3D, sigmas NaN), `summary.json`. `network_adjust` adjusts it as one free network with
the photogrammetric camera model: `points3d.parquet` (target_id = the imported point number),
`points3d_covariance.parquet` (full, when small), `network_poses`, `network_interior`,
`network_residuals`, `network_distances` and `summary.json` (sigma0_mm, redundancy, n_points...).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import Field

from ivmp_core.params import Params
from ivmp_core.photogrammetry.aicon_network import (
    NetworkParams,
    adjust_from_start,
    network_inputs,
)
from ivmp_core.photogrammetry.free_network import FreeNetworkResult
from ivmp_core.photogrammetry.network_start import NetworkStart, NetworkStartParams, orient_network
from ivmp_core.photogrammetry.photogrammetric_camera import INTERIOR_NAMES
from tasks.stage import StageResult, StageSpec, run_stage_naming_errors
from tasks.storage.network_tables import (
    camera_from_table,
    distances_from_table,
    interior_table,
    points_from_table,
)
from tasks.storage.schemas import (
    NETWORK_DISTANCES,
    NETWORK_IMAGE_POINTS,
    NETWORK_INTERIOR,
    NETWORK_POSES,
    NETWORK_RESIDUALS,
    POINTS3D,
    POINTS3D_COVARIANCE,
)
from tasks.storage.store import StageRef, StageWriter, Store

ORIENT_SPEC = StageSpec("network_orient", 1)
ADJUST_SPEC = StageSpec("network_adjust", 1)


class NetworkOrientParams(Params):
    """What the orientation from scratch depends on."""

    exclude_points: tuple[int, ...] = ()
    start: NetworkStartParams = Field(default_factory=NetworkStartParams)


def progress_line(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _inputs(store: Store, ref: StageRef, params: NetworkParams):
    files = json.loads((Path(ref.dir) / "files.json").read_text())
    names = (files["phc"], files["ior"], files.get("scale", ".scale"))
    obs = points_from_table(store.read_table(ref, NETWORK_IMAGE_POINTS), names[0])
    interior = store.read_table(ref, NETWORK_INTERIOR)
    cameras = [camera_from_table(g, params.free_interior) for _, g in interior.groupby("camera_id")]
    distances = distances_from_table(store.read_table(ref, NETWORK_DISTANCES))
    return network_inputs(obs, cameras, distances, params, names)


def _poses_table(image_ids, poses, sigma, notes) -> pd.DataFrame:
    deg = np.rad2deg(poses[:, 3:])
    return pd.DataFrame(
        {
            "image_id": np.asarray(image_ids, dtype=np.int64),
            "x0_mm": poses[:, 0],
            "y0_mm": poses[:, 1],
            "z0_mm": poses[:, 2],
            "omega_deg": deg[:, 0],
            "phi_deg": deg[:, 1],
            "kappa_deg": deg[:, 2],
            "s_x0_mm": sigma[:, 0],
            "s_y0_mm": sigma[:, 1],
            "s_z0_mm": sigma[:, 2],
            "oriented": np.isfinite(poses).all(axis=1),
            "note": notes,
        }
    )


def _points_table(point_ids, points, sigma) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "target_id": [str(int(p)) for p in point_ids],
            "x_mm": points[:, 0],
            "y_mm": points[:, 1],
            "z_mm": points[:, 2],
            "sx_mm": sigma[:, 0],
            "sy_mm": sigma[:, 1],
            "sz_mm": sigma[:, 2],
            "panel": None,
            "on_surface": True,  # an imported network: every point as given
        }
    )


def _orient(
    writer: StageWriter, params: NetworkOrientParams, inputs: dict[str, StageRef], store: Store
) -> None:
    net = NetworkParams(exclude_points=params.exclude_points, start=params.start)
    data, _, camera = _inputs(store, inputs["network_import"], net)
    start = orient_network(data, camera, params.start, progress=progress_line)
    why = dict(start.left_out)
    notes = [why.get(int(i), "") for i in data.image_ids]
    nan = np.full((len(data.image_ids), 3), np.nan)
    writer.write_table(
        NETWORK_POSES, _poses_table(data.image_ids, start.poses, nan, notes), name="start_poses"
    )
    writer.write_table(
        POINTS3D,
        _points_table(data.point_ids, start.points, np.full_like(start.points, np.nan)),
        name="start_points",
    )
    writer.write_json(
        "summary.json",
        {
            "start_pair": list(start.start_pair),
            "left_out": [list(x) for x in start.left_out],
            "n_images": len(data.image_ids),
        },
    )


def _start_from_tables(store: Store, ref: StageRef, data) -> NetworkStart:
    poses_df = (
        store.read_table(ref, NETWORK_POSES, name="start_poses")
        .set_index("image_id")
        .loc[data.image_ids]
    )
    pts_df = store.read_table(ref, POINTS3D, name="start_points").set_index("target_id")
    pts_df = pts_df.loc[[str(int(p)) for p in data.point_ids]]
    poses = poses_df[["x0_mm", "y0_mm", "z0_mm", "omega_deg", "phi_deg", "kappa_deg"]].to_numpy(
        float, copy=True
    )
    poses[:, 3:] = np.deg2rad(poses[:, 3:])
    left = tuple(
        (int(i), str(n)) for i, n in zip(poses_df.index, poses_df["note"], strict=True) if n
    )
    return NetworkStart(poses, pts_df[["x_mm", "y_mm", "z_mm"]].to_numpy(float), left, (0, 0))


def _covariance_long(point_ids, full: np.ndarray) -> pd.DataFrame:
    n = full.shape[0]
    iu, ju = np.triu_indices(n)
    labels = np.array([str(int(p)) for p in point_ids])
    axes = np.array(["x", "y", "z"])
    return pd.DataFrame(
        {
            "target_id_a": labels[iu // 3],
            "axis_a": axes[iu % 3],
            "target_id_b": labels[ju // 3],
            "axis_b": axes[ju % 3],
            "cov_mm2": full[iu, ju],
        }
    )


def _adjust(
    writer: StageWriter, params: NetworkParams, inputs: dict[str, StageRef], store: Store
) -> None:
    data, rows, camera = _inputs(store, inputs["network_import"], params)
    start = _start_from_tables(store, inputs["network_orient"], data)
    t0 = time.perf_counter()
    outcome = adjust_from_start(data, rows, camera, start, params, progress=progress_line)
    seconds = time.perf_counter() - t0
    r: FreeNetworkResult = outcome.result
    sub = outcome.data
    sigma = np.sqrt(np.einsum("pii->pi", r.point_cov_mm2))
    writer.write_table(POINTS3D, _points_table(sub.point_ids, r.points, sigma))
    if r.point_cov_full_mm2 is not None:
        writer.write_table(
            POINTS3D_COVARIANCE, _covariance_long(sub.point_ids, r.point_cov_full_mm2)
        )
    # every imported image: adjusted, or left out with why
    poses = np.full((len(data.image_ids), 6), np.nan)
    psig = np.full((len(data.image_ids), 3), np.nan)
    at = np.searchsorted(data.image_ids, sub.image_ids)
    poses[at], psig[at] = r.poses, r.pose_sigma[:, :3]
    why = dict(outcome.left_out)
    notes = [
        why.get(int(i), "" if k in set(at.tolist()) else "no triangulated point")
        for k, i in enumerate(data.image_ids)
    ]
    writer.write_table(NETWORK_POSES, _poses_table(data.image_ids, poses, psig, notes))
    free = [INTERIOR_NAMES[i] for i in r.camera.free_indices()]
    isig = dict(zip(free, np.sqrt(np.diag(r.interior_cov)), strict=True))
    writer.write_table(NETWORK_INTERIOR, interior_table(r.camera, isig))
    test = r.test_value
    writer.write_table(
        NETWORK_RESIDUALS,
        pd.DataFrame(
            {
                "image_id": sub.image_ids[sub.image_index],
                "point_id": sub.point_ids[sub.point_index],
                "vx_mm": r.residual_mm[:, 0],
                "vy_mm": r.residual_mm[:, 1],
                "test_x": test[:, 0],
                "test_y": test[:, 1],
                "used": r.used,
            }
        ),
    )
    dist = store.read_table(inputs["network_import"], NETWORK_DISTANCES)
    adjusted = {
        (int(sub.point_ids[a]), int(sub.point_ids[b])): float(v)
        for (a, b), v in zip(sub.distance_points, r.distance_adjusted_mm, strict=True)
    }
    dist["adjusted_mm"] = [
        adjusted.get((int(a), int(b)), np.nan)
        for a, b in zip(dist["point_a"], dist["point_b"], strict=True)
    ]
    writer.write_table(NETWORK_DISTANCES, dist)
    rms = np.sqrt(np.mean(r.residual_mm[r.used] ** 2, axis=0))
    writer.write_json(
        "summary.json",
        {
            "sigma0_mm": r.sigma0_mm,
            "sigma_image_mm": params.adjust.sigma_image_mm,
            "redundancy": r.redundancy,
            "n_points": len(sub.point_ids),
            "n_images": len(sub.image_ids),
            "n_image_points": int(r.used.sum()),
            "rms_vx_mm": float(rms[0]),
            "rms_vy_mm": float(rms[1]),
            "outliers": [list(o) for o in r.outliers],
            "left_out_images": [list(x) for x in outcome.left_out],
            "iterations": r.n_iterations,
            "redundancy_numbers": "exact" if r.point_cov_full_mm2 is not None else "mean r/n",
            "adjust_seconds": round(seconds, 3),
            "rms_sigma_mm": np.sqrt(np.mean(sigma**2, axis=0)).tolist(),
            "scale_bars_mm": {f"{a}-{b}": v for (a, b), v in adjusted.items()},
            "interior_free": free,
            "interior_correlation": np.round(
                r.interior_cov
                / np.sqrt(np.outer(np.diag(r.interior_cov), np.diag(r.interior_cov))),
                4,
            ).tolist(),
        },
    )


def run_orient(
    store_root: str, params: NetworkOrientParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), ORIENT_SPEC, params, inputs, _orient, refresh=refresh
    )


def run_adjust(
    store_root: str, params: NetworkParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), ADJUST_SPEC, params, inputs, _adjust, refresh=refresh
    )
