"""Observation-level simulation: the scene's targets projected into given rig poses, plus noise.

No rendering: each target that a camera sees well enough to be measured becomes one observation
row at the centroid of its image (or, on request, the image of its 3D centre) plus Gaussian noise of a chosen size (the size extraction
achieves, see `bench/extract.py`). Fast enough for Monte Carlo studies of the bundle adjustment
and of the flatness uncertainty (hundreds of repetitions), and for unit tests of the
photogrammetry without images. Truth comes back separately and must never reach a processing
stage; only tests and benches compare against it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, CameraIntrinsics, Rig
from ivmp_core.geometry.kinematics import invert
from ivmp_core.params import Params
from ivmp_core.simulation.render import ellipse_truth
from ivmp_core.simulation.scene import Scene
from ivmp_core.targets.centre_bias import distorted_images_px


class ObservationNoise(Params):
    """What is simulated: centre noise and which targets count as measured."""

    noise_px: float = 0.015  # 1-sigma per axis; extraction's RMSE on full-resolution renders
    min_diameter_px: float = 4.0  # extraction's declared floor (minor axis)
    border_px: float = 10.0
    max_incidence_deg: float = 75.0
    seed: int = 0
    centres: Literal["image", "projected"] = "image"
    """"image": the centroid of the dot's (distorted) image, which extraction measures, so the
    observations carry the perspective eccentricity the adjustment corrects; "projected": the
    image of the 3D centre (an idealised extractor with nothing to correct)."""


@dataclass(frozen=True)
class SimulatedObservations:
    """``observations``: the OBSERVATIONS columns (image_id, u_px, v_px, ellipse axes, code_id
    (Int64, NA = uncoded), sigma_px, covariances, quality columns); ``images``: image_id,
    station_id, camera, width_px, height_px; ``truth``: image_id, target_id (int64), u_px, v_px
    (the noise-free image of the 3D centre) and measured_u_px, measured_v_px (the noise-free
    observation: the image centroid, or u_px, v_px with ``centres="projected"``) in the same
    row order as ``observations``."""

    observations: pd.DataFrame
    images: pd.DataFrame
    truth: pd.DataFrame


def image_id_for(station_id: int, camera: str) -> str:
    """The acquisition's image naming (`tasks/stages/acquire.py`): ``s012_main``."""
    return f"s{station_id:03d}_{camera}"


def measured_axes_px(
    scene: Scene, camera: CameraIntrinsics, cam_from_world: np.ndarray, target_ids: np.ndarray
) -> np.ndarray:
    """(n, 2) semi-axes px of the targets' distorted images, as an ideal ellipse fit sees them."""
    index = {int(t): i for i, t in enumerate(scene.target_id.tolist())}
    rows = np.array([index[int(t)] for t in target_ids], dtype=np.int64)
    if not len(rows):
        return np.zeros((0, 2))
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    _, axes = distorted_images_px(
        camera.matrix,
        camera.dist,
        scene.centre_mm[rows] @ r.T + t,
        scene.normal[rows] @ r.T,
        scene.radius_mm[rows],
        n_vertices=256,
    )
    return axes


def simulate_observations(
    scene: Scene,
    rig: Rig,
    world_from_rig: Mapping[int, np.ndarray],
    noise: ObservationNoise | None = None,
) -> SimulatedObservations:
    """Observations of ``scene`` from the rig at each station.

    Args:
        scene: targets (panel and scale-bar ends) in the world frame, mm.
        rig: the cameras that take the images (the *true* rig in a simulation).
        world_from_rig: station_id -> 4x4 float64 pose of the rig (main camera) frame, mm.
        noise: noise size, measurability limits and seed.
    Returns:
        `SimulatedObservations`, rows ordered by station, camera (main first), target.
    """
    noise = noise or ObservationNoise()
    if not world_from_rig:
        raise InputError("no stations to simulate")
    rng = np.random.default_rng(noise.seed)
    cos_max = np.cos(np.radians(noise.max_incidence_deg))
    code_of = dict(zip(scene.target_id.tolist(), scene.code_id.tolist(), strict=True))
    obs, imgs, truth = [], [], []
    for station_id in sorted(world_from_rig):
        rig_from_world = invert(np.asarray(world_from_rig[station_id], dtype=float))
        for cam in CAMERAS:
            intr = rig.intrinsics(cam)
            image_id = image_id_for(int(station_id), cam)
            imgs.append(
                {
                    "image_id": image_id,
                    "station_id": int(station_id),
                    "camera": cam,
                    "width_px": int(intr.width_px),
                    "height_px": int(intr.height_px),
                }
            )
            cam_from_world = rig.cam_from_rig(cam) @ rig_from_world
            geo = ellipse_truth(scene, intr, cam_from_world)
            b = noise.border_px
            with np.errstate(invalid="ignore"):
                seen = (
                    (geo["depth_mm"] > 0)
                    & (geo["ue_px"] - geo["major_px"] >= b)
                    & (geo["ue_px"] + geo["major_px"] <= intr.width_px - 1 - b)
                    & (geo["ve_px"] - geo["major_px"] >= b)
                    & (geo["ve_px"] + geo["major_px"] <= intr.height_px - 1 - b)
                    & (2.0 * geo["minor_px"] >= noise.min_diameter_px)
                    & (np.cos(np.radians(geo["incidence_deg"])) >= cos_max)
                )
            g = geo[seen.to_numpy()]
            n = len(g)
            # An ellipse fit measures the dot's distorted image, not its pinhole ellipse (4-5 %
            # smaller along the radius 700 px off-centre under the quick lens).
            axes = measured_axes_px(scene, intr, cam_from_world, g["target_id"].to_numpy())
            duv = rng.normal(0.0, noise.noise_px, size=(n, 2))
            col_u, col_v = ("uc_px", "vc_px") if noise.centres == "image" else ("u_px", "v_px")
            code = np.array([code_of[int(t)] for t in g["target_id"]], dtype=np.int64)
            obs.append(
                pd.DataFrame(
                    {
                        "image_id": image_id,
                        "u_px": g[col_u].to_numpy() + duv[:, 0],
                        "v_px": g[col_v].to_numpy() + duv[:, 1],
                        "semi_major_px": axes[:, 0],
                        "semi_minor_px": axes[:, 1],
                        "angle_deg": np.mod(g["angle_deg"].to_numpy(), 180.0),
                        "code_id": pd.array(np.where(code > 0, code, 0), dtype="Int64"),
                        "sigma_px": noise.noise_px,
                        "cov_uu_px2": noise.noise_px**2,
                        "cov_uv_px2": 0.0,
                        "cov_vv_px2": noise.noise_px**2,
                        "quality": 1.0,
                        "contrast": 100.0,
                        "snr": 50.0,
                        "residual_px": noise.noise_px,
                        # No blur: nothing for `blur_corrected_axes_px` to add back.
                        "edge_width_px": 0.0,
                        "peak_ratio": 1.0,
                        "n_edge_points": np.int64(64),
                        "polarity": "light",
                        "is_donut": False,
                        "has_ring": code > 0,
                        "ring_confidence": np.where(code > 0, 1.0, np.nan),
                        "saturated": False,
                        "marginal": False,
                    }
                )
            )
            truth.append(
                pd.DataFrame(
                    {
                        "image_id": image_id,
                        "target_id": g["target_id"].to_numpy(dtype=np.int64),
                        "u_px": g["u_px"].to_numpy(),
                        "v_px": g["v_px"].to_numpy(),
                        "measured_u_px": g[col_u].to_numpy(),
                        "measured_v_px": g[col_v].to_numpy(),
                    }
                )
            )
    observations = pd.concat(obs, ignore_index=True)
    observations["code_id"] = observations["code_id"].mask(observations["code_id"] == 0)
    return SimulatedObservations(
        observations=observations,
        images=pd.DataFrame(imgs),
        truth=pd.concat(truth, ignore_index=True),
    )
