"""The diagnosis' pieces on known truth: the annulus plane, the clustered regression."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parents[2] / "bench")]

from real_centring_bias import _plane, neighbour_correlation, regress  # noqa: E402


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
