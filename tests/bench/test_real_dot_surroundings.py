"""The measurements around a dot on known truth: the annulus plane, the centroid, the obliquity."""

from __future__ import annotations

import numpy as np

from ivmp_core.photogrammetry.network import Network
from tests.conftest import bench_module

_mod = bench_module("real_dot_surroundings")
centroid_offset = _mod.centroid_offset
fit_plane = _mod.fit_plane
ring_offset = _mod.ring_offset
viewing = _mod.viewing


def test_fit_plane_recovers_a_known_gradient_around_a_bright_dot() -> None:
    yy, xx = np.mgrid[0:80, 0:80].astype(float)
    u, v, a = 40.3, 38.7, 8.0
    img = 50.0 + 0.8 * (xx - u) - 0.3 * (yy - v)
    img[np.hypot(xx - u, yy - v) < a] += 150.0  # the dot must not leak into the annulus
    level, gu, gv, n = fit_plane(img, u, v, 1.35 * a, 1.85 * a)
    assert n > 100
    assert abs(level - 50.0) < 0.05 and abs(gu - 0.8) < 1e-3 and abs(gv + 0.3) < 1e-3


def test_centroid_offset_finds_a_symmetric_dot_off_the_given_centre() -> None:
    yy, xx = np.mgrid[0:60, 0:60].astype(float)
    true_u, true_v = 30.37, 29.81
    img = (
        40.0
        + 0.5 * (xx - 30)
        + 200.0 * np.exp(-((xx - true_u) ** 2 + (yy - true_v) ** 2) / (2 * 3.0**2))
    )
    plane = fit_plane(img, 30.0, 30.0, 1.35 * 9.0, 1.85 * 9.0)
    du, dv = centroid_offset(img, 30.0, 30.0, 1.3 * 9.0, plane)
    assert abs(du - 0.37) < 0.01 and abs(dv + 0.19) < 0.01


def test_viewing_gives_the_plane_tilt_as_obliquity_on_the_axis() -> None:
    tilt = np.radians(30.0)
    x, y = np.meshgrid(np.linspace(-200, 200, 5), np.linspace(-200, 200, 5))
    pts = np.stack([x.ravel(), y.ravel() * np.cos(tilt), 1000.0 + y.ravel() * np.sin(tilt)], 1)
    n = len(pts)
    k = np.array([1000.0, 1000.0, 500.0, 500.0, 0, 0, 0, 0, 0])
    net = Network(
        R=np.eye(3)[None],
        t=np.zeros((1, 3)),
        assistant_from_main=np.eye(4),
        intrinsics=np.stack([k, k]),
        X=pts,
        frame=np.zeros(n, dtype=int),
        camera=np.zeros(n, dtype=int),
        point=np.arange(n),
        uv=1000.0 * pts[:, :2] / pts[:, 2:] + 500.0,
        sigma=np.full(n, 0.02),
    )
    view = viewing(net, np.ones(n, dtype=bool))
    centre = n // 2  # the point on the optical axis
    assert abs(view["theta_deg"][centre] - 30.0) < 0.01
    # the normal leans along the image v axis (the plane is tilted about x)
    assert abs(abs(view["tilt_v"][centre]) - 1.0) < 1e-6 and abs(view["tilt_u"][centre]) < 1e-6


def test_ring_offset_points_to_the_ring_sector_that_carries_the_light() -> None:
    yy, xx = np.mgrid[0:100, 0:100].astype(float)
    u, v, a = 50.0, 50.0, 8.0
    r, ang = np.hypot(xx - u, yy - v), np.arctan2(yy - v, xx - u)
    img = np.full((100, 100), 20.0)
    img[r < a] = 200.0
    img[(r > 2.0 * a) & (r < 3.0 * a) & (np.abs(ang) < 0.5)] = 180.0  # one sector at +u
    du, dv = ring_offset(img, u, v, a)
    assert 2.0 * a < du < 3.0 * a and abs(dv) < 0.05
