"""Point sets with known flatness for the flatness tests, and an independent brute-force width.

Every constructed set lies between the planes z = +-w/2 of its own frame, touches them at a
known certificate (3 + 1 or 2 + 2) that satisfies the minimum-zone optimality condition, and
keeps every other point strictly inside; so its minimum zone is exactly w with normal z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

LENGTH_MM = 10_000.0
WIDTH_MM = 2_500.0


@dataclass(frozen=True)
class KnownZone:
    points_mm: np.ndarray  # (n, 3)
    flatness_mm: float
    normal: np.ndarray  # (3,) unit, +z of the construction frame (after the pose)
    upper: tuple[int, ...]
    lower: tuple[int, ...]


def deformed_panel(
    kind: str,
    n: int = 191,
    amplitude_mm: float = 1.0,
    seed: int = 0,
    noise_mm: float = 0.01,
) -> np.ndarray:
    """Targets on a 10 m x 2.5 m panel deformed by `kind`, peak deviation `amplitude_mm`.

    Returns (n, 3) float64, mm, panel frame (x along the 10 m side, z out of the panel).
    """
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, LENGTH_MM, n)
    y = rng.uniform(0.0, WIDTH_MM, n)
    u, v = 2.0 * x / LENGTH_MM - 1.0, 2.0 * y / WIDTH_MM - 1.0
    shapes = {
        "bow": u**2 + 0.4 * v**2,
        "twist": u * v,
        "waves": np.sin(3.0 * np.pi * u + 0.3) * np.cos(2.0 * np.pi * v),
        "dent": -np.exp(-((u - 0.3) ** 2 + (v + 0.2) ** 2) / 0.05),
        "mix": 0.5 * u**2 + 0.3 * u * v + 0.2 * np.sin(5.0 * u),
    }
    z = shapes[kind] - shapes[kind].mean()
    z *= amplitude_mm / np.abs(z).max()
    return np.column_stack([x, y, z + rng.normal(0.0, noise_mm, n)])


def pose(points: np.ndarray, rotation: np.ndarray, shift_mm: np.ndarray) -> np.ndarray:
    """Apply p -> rotation @ p + shift to (n, 3) points."""
    return points @ np.asarray(rotation).T + np.asarray(shift_mm)


def random_rotation(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


def tilt(deg: float, axis: str = "x") -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def _interior(rng: np.random.Generator, n: int, w: float) -> np.ndarray:
    x = rng.uniform(-LENGTH_MM / 2, LENGTH_MM / 2, n)
    y = rng.uniform(-WIDTH_MM / 2, WIDTH_MM / 2, n)
    z = rng.uniform(-0.45 * w, 0.45 * w, n)
    return np.column_stack([x, y, z])


def _finish(
    core: np.ndarray,
    inner: np.ndarray,
    w: float,
    rng: np.random.Generator,
    rotation: np.ndarray,
    shift: np.ndarray,
    n_up: int,
) -> KnownZone:
    pts = np.vstack([inner, core])
    order = rng.permutation(len(pts))
    pts = pts[order]
    where = np.argsort(order)  # where[k] = new index of old point k
    first = len(inner)
    upper = tuple(sorted(int(where[first + k]) for k in range(n_up)))
    lower = tuple(sorted(int(where[first + k]) for k in range(n_up, len(core))))
    return KnownZone(
        pose(pts, rotation, shift), w, rotation @ np.array([0.0, 0.0, 1.0]), upper, lower
    )


def slab_3_plus_1(
    seed: int = 0,
    n: int = 191,
    w: float = 1.2,
    rotation: np.ndarray | None = None,
    shift_mm: np.ndarray | None = None,
) -> KnownZone:
    """Three points on the upper plane around one on the lower plane (its foot inside them)."""
    rng = np.random.default_rng(seed)
    h = w / 2
    core = np.array(
        [
            [-4500.0, -1100.0, h],
            [4600.0, -1000.0, h],
            [300.0, 1200.0, h],  # upper triangle
            [200.0, -100.0, -h],  # lower point, foot inside the triangle
        ]
    )
    return _finish(
        core,
        _interior(rng, n - 4, w),
        w,
        rng,
        np.eye(3) if rotation is None else rotation,
        np.zeros(3) if shift_mm is None else shift_mm,
        3,
    )


def slab_2_plus_2(
    seed: int = 0,
    n: int = 191,
    w: float = 1.6,
    rotation: np.ndarray | None = None,
    shift_mm: np.ndarray | None = None,
) -> KnownZone:
    """Two points on each plane whose segments cross in projection (a twisted panel)."""
    rng = np.random.default_rng(seed)
    h = w / 2
    core = np.array(
        [
            [-4900.0, -1200.0, h],
            [4800.0, 1150.0, h],  # upper diagonal
            [-4700.0, 1230.0, -h],
            [4950.0, -1180.0, -h],  # lower diagonal
        ]
    )
    return _finish(
        core,
        _interior(rng, n - 4, w),
        w,
        rng,
        np.eye(3) if rotation is None else rotation,
        np.zeros(3) if shift_mm is None else shift_mm,
        2,
    )


def brute_force_flatness(points: np.ndarray) -> float:
    """Minimum width by exhaustion: every facet normal and every edge-pair cross product.

    Independent of ivmp_core: qhull on the raw points, O(E^2 h) work (small sets only).
    """
    p = np.asarray(points, dtype=np.float64)
    p = p - p.mean(axis=0)
    hull = ConvexHull(p)
    v = p[hull.vertices]
    edges = set()
    for tri in hull.simplices:
        for a, b in ((0, 1), (1, 2), (0, 2)):
            edges.add(tuple(sorted((int(tri[a]), int(tri[b])))))
    e = np.array(sorted(edges))
    d = p[e[:, 1]] - p[e[:, 0]]
    cross = np.cross(d[:, None, :], d[None, :, :]).reshape(-1, 3)
    norm = np.linalg.norm(cross, axis=1)
    dirs = np.vstack(
        [
            hull.equations[:, :3],
            cross[norm > 1e-9 * norm.max()] / norm[norm > 1e-9 * norm.max()][:, None],
        ]
    )
    best = np.inf
    for start in range(0, len(dirs), 4096):
        proj = dirs[start : start + 4096] @ v.T
        best = min(best, float((proj.max(axis=1) - proj.min(axis=1)).min()))
    return best
