"""Simulated inputs for the reconstruction's tests and the scoring against truth.

Not a test module. Truth (target per observation row, true poses and points) only builds the
inputs' counterpart and scores results; `reconstruct` never sees it.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from ivmp_core.geometry.camera_model import Rig, default_rig
from ivmp_core.geometry.kinematics import invert, rotation_from_rotvec
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
from ivmp_core.simulation.observations import ObservationNoise, simulate_observations
from ivmp_core.simulation.scene import Scene, SceneParams, build_scene

SCENES = Path(__file__).resolve().parents[3] / "configs" / "scenes"


@dataclass(frozen=True)
class Sim:
    scene: Scene
    rig: Rig  # the cameras that took the images (truth)
    world_from_rig: dict[int, np.ndarray]
    observations: pd.DataFrame
    images: pd.DataFrame
    truth_label: np.ndarray  # (N,) object: our label of the true target of each row


def scene_params(name: str) -> SceneParams:
    with open(SCENES / f"{name}.toml", "rb") as f:
        return SceneParams(**tomllib.load(f))


def perturbed(rig: Rig, seed: int = 1) -> Rig:
    """The rig as it really is when the calibration (``rig``) is slightly off: focal
    lengths by ~0.3 px, principal points by ~0.3 px, k1 by 1e-4, the relative pose by
    ~5 arcsec and ~0.03 mm."""
    rng = np.random.default_rng(seed)
    cams = {}
    for name in ("main", "assistant"):
        c = rig.intrinsics(name)
        d = list(c.dist)
        d[0] += 1e-4 * rng.standard_normal()
        cams[name] = c.model_copy(
            update={
                "fx_px": c.fx_px + 0.3 * rng.standard_normal(),
                "fy_px": c.fy_px + 0.3 * rng.standard_normal(),
                "cx_px": c.cx_px + 0.3 * rng.standard_normal(),
                "cy_px": c.cy_px + 0.3 * rng.standard_normal(),
                "dist": tuple(d),
            }
        )
    r = rotation_from_rotvec(np.radians(5.0 / 3600.0) * rng.standard_normal(3)) @ np.asarray(rig.R)
    t = np.asarray(rig.t_mm) + 0.03 * rng.standard_normal(3)
    return Rig(
        main=cams["main"],
        assistant=cams["assistant"],
        R=tuple(tuple(float(v) for v in row) for row in r),  # type: ignore[arg-type]
        t_mm=tuple(float(v) for v in t),  # type: ignore[arg-type]
    )


@lru_cache(maxsize=8)
def simulate(
    scene_name: str = "default", noise_px: float = 0.05, seed: int = 3, perturb: bool = False
) -> Sim:
    scene = build_scene(scene_params(scene_name))
    nominal = default_rig("full")
    plan = plan_stations(scene, nominal, PlanParams())
    poses = {int(r["station_id"]): planned_pose(r) for _, r in plan.stations.iterrows()}
    true_rig = perturbed(nominal) if perturb else nominal
    sim = simulate_observations(
        scene, true_rig, poses, ObservationNoise(noise_px=noise_px, seed=seed)
    )
    code_of = dict(zip(scene.target_id.tolist(), scene.code_id.tolist(), strict=True))
    labels = np.array(
        [str(code_of[t]) if code_of[t] > 0 else f"t{t}" for t in sim.truth["target_id"]],
        dtype=object,
    )
    return Sim(scene, true_rig, poses, sim.observations, sim.images, labels)


def correspondence_errors(tracks: pd.DataFrame, sim: Sim) -> dict[str, int]:
    """Counts against truth: coded rows labelled with another code, uncoded tracks holding two
    true targets, true targets split over two tracks, true targets missing."""
    truth = sim.truth_label[tracks["obs_index"].to_numpy()]
    t = tracks.assign(truth=truth)
    coded = t[~t["target_id"].str.startswith("u")]
    unc = t[t["target_id"].str.startswith("u")]
    return {
        "wrong_code": int((coded["target_id"] != coded["truth"]).sum()),
        "mixed_tracks": int((unc.groupby("target_id")["truth"].nunique() > 1).sum()),
        "split_targets": int((t.groupby("truth")["target_id"].nunique() > 1).sum()),
        "missing_targets": len(set(sim.truth_label) - set(t["truth"])),
    }


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: (s, R, t) minimising |dst - (s R src + t)|^2 over (K, 3) point sets."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    e = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / (a**2).sum(axis=1).mean())
    return s, r, md - s * r @ ms


def pose_errors(poses: pd.DataFrame, sim: Sim) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera-centre errors (S,) mm and rotation errors (S,) deg of the registered stations
    after the similarity that best maps estimated centres to true ones; and its scale."""
    reg = poses[poses["registered"]]
    est_r, est_c, true_r, true_c = [], [], [], []
    for _, p in reg.iterrows():
        qw, qx, qy, qz = p[["qw", "qx", "qy", "qz"]].to_numpy(dtype=float)
        r = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        t = p[["tx_mm", "ty_mm", "tz_mm"]].to_numpy(dtype=float)
        est_r.append(r)
        est_c.append(-r.T @ t)
        wfr = sim.world_from_rig[int(p["station_id"])]
        true_r.append(invert(wfr)[:3, :3])
        true_c.append(wfr[:3, 3])
    s, r, t = similarity(np.array(est_c), np.array(true_c))
    centre_err = np.linalg.norm(np.array(est_c) @ (s * r).T + t - np.array(true_c), axis=1)
    rot_err = []
    for re, rt in zip(est_r, true_r, strict=True):
        # rig_from_world maps: true = re @ r^T (world change)
        d = (re @ r.T) @ rt.T
        rot_err.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    return centre_err, np.array(rot_err), s


def degraded(
    sim: Sim, rng_seed: int, missing: float, n_spurious: int
) -> tuple[pd.DataFrame, np.ndarray, np.random.Generator]:
    """What a poor extraction makes of ``sim``: a fraction ``missing`` of the rows lost and
    ``n_spurious`` blobs per image anywhere (uncoded). Returns the observations, their truth
    labels (None for blobs) and the generator, for more damage in the same sequence."""
    rng = np.random.default_rng(rng_seed)
    obs = sim.observations
    keep = rng.random(len(obs)) > missing
    extra = []
    for iid in sim.images["image_id"]:
        extra.append(
            pd.DataFrame(
                {
                    "image_id": iid,
                    "u_px": rng.uniform(20, 6556, n_spurious),
                    "v_px": rng.uniform(20, 4364, n_spurious),
                    "code_id": pd.array([pd.NA] * n_spurious, dtype="Int64"),
                    "sigma_px": float(obs["sigma_px"].median()),
                }
            )
        )
    rows = pd.concat([obs[keep]] + extra, ignore_index=True)
    labels = np.concatenate([sim.truth_label[keep], [None] * (len(rows) - int(keep.sum()))])
    return rows, labels, rng
