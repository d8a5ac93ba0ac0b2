"""The diagnosis' pieces on known truth: the annulus plane, the clustered regression."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parents[2] / "bench")]

from real_centring_bias import (  # noqa: E402
    _plane,
    centroid_offset,
    neighbour_correlation,
    regress,
    viewing,
)

from ivmp_core.photogrammetry.network import Network  # noqa: E402


def test_plane_recovers_a_known_gradient_around_a_bright_dot() -> None:
    yy, xx = np.mgrid[0:80, 0:80].astype(float)
    u, v, a = 40.3, 38.7, 8.0
    img = 50.0 + 0.8 * (xx - u) - 0.3 * (yy - v)
    img[np.hypot(xx - u, yy - v) < a] += 150.0  # the dot must not leak into the annulus
    level, gu, gv, n = _plane(img, u, v, 1.35 * a, 1.85 * a)
    assert n > 100
    assert abs(level - 50.0) < 0.05 and abs(gu - 0.8) < 1e-3 and abs(gv + 0.3) < 1e-3


def test_regress_recovers_a_planted_slope_with_an_honest_clustered_sigma() -> None:
    rng = np.random.default_rng(5)
    n, images = 4000, 40
    cluster = np.repeat(np.arange(images), n // images)
    p = rng.normal(0, 0.05, (n, 2))
    x = np.stack([p, np.stack([-p[:, 1], p[:, 0]], 1)], 2)
    # a per-image offset field (correlated within an image) plus white noise
    r = 0.3 * p + rng.normal(0, 0.01, (images, 2))[cluster] + rng.normal(0, 0.01, (n, 2))
    fit = regress(r, x, cluster)
    assert abs(fit["beta"][0] - 0.3) < 4 * fit["sigma"][0]
    assert abs(fit["beta"][1]) < 4 * fit["sigma"][1]
    assert 0.2 < fit["explained"] < 0.6
    # the per-image offsets make neighbouring residuals correlate; removing the fit leaves them
    uv = rng.uniform(0, 400, (n, 2))
    after = neighbour_correlation(cluster, uv, r - fit["fit"])
    assert 0.3 < after < 0.7


def test_centroid_offset_finds_a_symmetric_dot_off_the_given_centre() -> None:
    yy, xx = np.mgrid[0:60, 0:60].astype(float)
    true_u, true_v = 30.37, 29.81
    img = (
        40.0
        + 0.5 * (xx - 30)
        + 200.0 * np.exp(-((xx - true_u) ** 2 + (yy - true_v) ** 2) / (2 * 3.0**2))
    )
    plane = _plane(img, 30.0, 30.0, 1.35 * 9.0, 1.85 * 9.0)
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
