"""A synthetic single-camera target network with known truth (tests and benches only).

A flat 1 m x 1 m grid of targets (20 mm waviness) seen from a dome of images with 90-degree
rolls, through the photogrammetric camera; Gaussian image noise; one diagonal scale bar.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.photogrammetry.free_network import NetworkData
from ivmp_core.photogrammetry.photogrammetric_camera import (
    PhotogrammetricCamera,
    angles_from_rotation,
    project,
)

TRUE_VALUES = np.array([-28.8, 0.02, -0.05, -1.1e-4, 1.5e-7, 0.0, 6e-6, -8e-6, -7e-5, -3e-5])


def true_camera(free=("c", "xh", "yh", "a1", "a2", "b1", "b2")) -> PhotogrammetricCamera:
    return PhotogrammetricCamera(1, TRUE_VALUES.copy(), 13.5, 36.0, 24.0, 8688, 5792, tuple(free))


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """Pose whose -z axis points from centre to target; returns (6,)."""
    back = centre - target
    z = back / np.linalg.norm(back)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.column_stack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    rot = rot @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return np.concatenate([centre, angles_from_rotation(rot[None])[0]])


def simulate(seed: int = 0, n_images: int = 24, grid: int = 7, sigma_mm: float = 0.0005):
    """Flat 1 m x 1 m object (z = small waviness), images on a dome with rolls; returns
    (NetworkData, camera, true poses (m, 6), true points (p, 3))."""
    rng = np.random.default_rng(seed)
    g = np.linspace(-500, 500, grid)
    xx, yy = np.meshgrid(g, g)
    pts = np.column_stack(
        [xx.ravel(), yy.ravel(), 20 * np.sin(xx.ravel() / 300) * np.cos(yy.ravel() / 400)]
    )
    poses = []
    for k in range(n_images):
        az = 2 * np.pi * k / n_images
        elev = np.deg2rad(55 + 15 * (k % 2))
        centre = 1500 * np.array(
            [np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)]
        )
        poses.append(_look_at(centre, rng.normal(0, 50, 3) * [1, 1, 0], (k % 4) * np.pi / 2))
    stacked = np.array(poses)
    cam = true_camera()
    img, pid, xy = [], [], []
    for i, pose in enumerate(stacked):
        pr = project(cam, np.repeat(pose[None], len(pts), 0), pts)
        inside = (np.abs(pr.xy_mm[:, 0]) < 17.5) & (np.abs(pr.xy_mm[:, 1]) < 11.5) & (pr.depth > 0)
        for q in np.flatnonzero(inside):
            img.append(i)
            pid.append(q)
            xy.append(pr.xy_mm[q] + rng.normal(0, sigma_mm, 2))
    a, b = 0, grid * grid - 1  # a diagonal scale bar between corner points
    data = NetworkData(
        image_ids=np.arange(1, n_images + 1),
        point_ids=np.arange(1, len(pts) + 1),
        image_index=np.array(img),
        point_index=np.array(pid),
        xy_mm=np.array(xy),
        distance_points=np.array([[a, b]]),
        distance_mm=np.array([np.linalg.norm(pts[b] - pts[a]) + rng.normal(0, 0.01)]),
        distance_sigma_mm=np.array([0.01]),
    )
    return data, cam, stacked, pts
