"""The diagnosis statistics on known truth: the clustered regression, the neighbour correlation."""

from __future__ import annotations

import numpy as np

from tests.conftest import bench_module

_mod = bench_module("real_field_regression")
neighbour_correlation = _mod.neighbour_correlation
regress = _mod.regress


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
