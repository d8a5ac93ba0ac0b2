"""Anisotropic observation weights: the whitening of each centre's 2x2 covariance."""

from __future__ import annotations

import numpy as np

from ivmp_core.photogrammetry.network import observation_shapes


def test_shapes_whiten_the_covariance_over_sigma_squared():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 2, 2))
    cov = a @ a.transpose(0, 2, 1) * 1e-4 + 1e-6 * np.eye(2)  # positive definite, px^2
    sigma = np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]))
    w = observation_shapes(cov, sigma)
    white = np.einsum("nij,njk,nlk->nil", w, cov / sigma[:, None, None] ** 2, w)
    np.testing.assert_allclose(white, np.broadcast_to(np.eye(2), white.shape), atol=1e-10)
    # Lower triangular (a Cholesky inverse): the u row does not depend on v.
    assert np.all(w[:, 0, 1] == 0.0)


def test_isotropic_and_unusable_covariances_give_the_identity():
    sigma = np.array([0.02, 0.02, 0.02, 0.02])
    cov = np.array(
        [
            np.eye(2) * 0.02**2,  # isotropic: sigma says it all
            [[1.0, 1.0], [1.0, 1.0]],  # singular
            [[np.nan, 0.0], [0.0, 1.0]],  # unknown (an observation without a covariance)
            [[-1.0, 0.0], [0.0, 1.0]],  # not positive
        ]
    )
    w = observation_shapes(cov, sigma)
    np.testing.assert_allclose(w, np.broadcast_to(np.eye(2), w.shape), atol=1e-12)


def test_an_elongated_error_is_down_weighted_along_its_major_axis():
    # Error 2x larger along a 30 deg axis than across it (an oblique target's ellipse).
    ang = np.radians(30.0)
    major, minor = np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)])
    cov = (4.0 * np.outer(major, major) + np.outer(minor, minor))[None] * 1e-4
    sigma = np.sqrt(0.5 * np.trace(cov[0]))[None]
    w = observation_shapes(cov, sigma)[0]
    assert np.linalg.norm(w @ major) < 0.5 * np.linalg.norm(w @ minor) + 1e-12
