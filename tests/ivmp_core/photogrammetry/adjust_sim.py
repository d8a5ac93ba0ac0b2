"""Observation-level test networks for the adjustment: truth, noisy observations, initial values.

Not a test module: shared by the adjustment's tests. Initial values are truth plus errors of a
platform's positioning and a rough triangulation (the real chain gets them from
`reconstruction.reconstruct`); truth is used only to build inputs and to score results.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pandas as pd

from ivmp_core.geometry.camera_model import Rig, default_rig
from ivmp_core.geometry.kinematics import invert, rotation_from_rotvec
from ivmp_core.photogrammetry.colmap_model import pose_row
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
from ivmp_core.simulation.observations import ObservationNoise, simulate_observations
from ivmp_core.simulation.scene import AntennaParams, SceneParams, TargetParams, build_scene

SMALL = SceneParams(
    antenna=AntennaParams(length_mm=4000.0, width_mm=1500.0),
    targets=TargetParams(count=70, coded_count=24),
)


def label(target_id: int, code_id: int) -> str:
    """Our target labels: a coded target's code, 'u<id>' for an uncoded one."""
    return str(code_id) if code_id > 0 else f"u{target_id}"


@dataclass(frozen=True)
class Case:
    rig: Rig
    observations: pd.DataFrame
    truth_uv: np.ndarray  # (n, 2) noise-free image points, observations' row order
    images: pd.DataFrame
    tracks: pd.DataFrame
    truth_points: pd.DataFrame  # target_id, x_mm, y_mm, z_mm, coded, kind
    truth_poses: dict[int, np.ndarray]  # rig_from_world
    bars: tuple[ScaleBarSpec, ...]
    projected_uv: np.ndarray  # (n, 2) images of the 3D centres (truth_uv minus eccentricity)


@lru_cache(maxsize=4)
def make_case(scene: SceneParams = SMALL, noise_px: float = 0.015) -> Case:
    sc = build_scene(scene)
    rig = default_rig()
    plan = plan_stations(sc, rig, PlanParams())
    world_from_rig = {int(r["station_id"]): planned_pose(r) for _, r in plan.stations.iterrows()}
    sim = simulate_observations(sc, rig, world_from_rig, ObservationNoise(noise_px=noise_px))
    code_of = dict(zip(sc.target_id.tolist(), sc.code_id.tolist(), strict=True))
    labels = [label(t, code_of[t]) for t in sim.truth["target_id"]]
    tracks = pd.DataFrame({"obs_index": np.arange(len(labels)), "target_id": labels})
    truth = pd.DataFrame(
        {
            "target_id": [label(t, c) for t, c in zip(sc.target_id, sc.code_id, strict=True)],
            "x_mm": sc.centre_mm[:, 0],
            "y_mm": sc.centre_mm[:, 1],
            "z_mm": sc.centre_mm[:, 2],
            "coded": sc.code_id > 0,
            "kind": sc.kind.astype(str),
        }
    )
    bars = tuple(
        ScaleBarSpec(
            bar_id=b.bar_id,
            target_id_a=str(b.target_id_a),
            target_id_b=str(b.target_id_b),
            certified_length_mm=b.certified_length_mm,
        )
        for b in sc.bars
    )
    return Case(
        rig,
        sim.observations,
        sim.truth[["measured_u_px", "measured_v_px"]].to_numpy(),
        sim.images,
        tracks,
        truth,
        {s: invert(w) for s, w in world_from_rig.items()},
        bars,
        sim.truth[["u_px", "v_px"]].to_numpy(),
    )


def noisy(case: Case, seed: int, noise_px: float) -> pd.DataFrame:
    """The case's observations with fresh Gaussian centre noise of ``noise_px`` per axis."""
    obs = case.observations.copy()
    rng = np.random.default_rng(seed)
    obs[["u_px", "v_px"]] = case.truth_uv + rng.normal(0.0, noise_px, case.truth_uv.shape)
    obs["sigma_px"] = noise_px
    return obs


def initial(
    case: Case, seed: int, pose_mm: float = 5.0, point_mm: float = 0.3, rot_deg: float = 0.1
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Initial poses (platform-like errors: ``pose_mm``, ``rot_deg`` per axis) and points."""
    rng = np.random.default_rng(seed)
    rows = []
    for s, p in case.truth_poses.items():
        d = np.eye(4)
        d[:3, :3] = rotation_from_rotvec(rng.normal(0.0, np.radians(rot_deg), 3))
        d[:3, 3] = rng.normal(0.0, pose_mm, 3)
        rows.append({**pose_row(s, d @ p), "registered": True})
    pts = case.truth_points[["target_id", "x_mm", "y_mm", "z_mm", "coded"]].copy()
    pts[["x_mm", "y_mm", "z_mm"]] += rng.normal(0.0, point_mm, (len(pts), 3))
    return pd.DataFrame(rows), pts


def rigid_align(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``p`` (N, 3) moved by the least-squares rotation + translation onto ``q`` (no scale)."""
    cp, cq = p.mean(0), q.mean(0)
    u, _, vt = np.linalg.svd((p - cp).T @ (q - cq))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = (u @ d @ vt).T
    return (p - cp) @ rot.T + cq


def errors(case: Case, points3d: pd.DataFrame) -> np.ndarray:
    """(N, 3) errors of points3d (antenna datum) against the truth rigidly aligned onto them
    (least squares, no scale), in points3d order and axes, mm."""
    truth = case.truth_points.set_index("target_id").loc[points3d["target_id"]]
    t = truth[["x_mm", "y_mm", "z_mm"]].to_numpy()
    p = points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()
    return p - rigid_align(t, p)
