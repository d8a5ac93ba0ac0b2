"""Monte Carlo flatness uncertainty: correlations, linear-propagation truth, PSD rule, panels."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.flatness.evaluation import evaluate_flatness
from ivmp_core.flatness.minimum_zone import minimum_zone
from ivmp_core.flatness.plane_fit import fit_plane
from ivmp_core.flatness.uncertainty import (
    UncertaintyParams,
    covariance_factor,
    flatness_uncertainty,
)
from tests.ivmp_core.flatness.flatness_cases import deformed_panel

FAST = UncertaintyParams(draws=150, seed=3, adaptive=False)


def _rigid_covariance(points: np.ndarray, shift_sd_mm: float, rot_sd_rad: float) -> np.ndarray:
    """Covariance of a common rigid-body error (datum): J diag(s^2) J^T, J = d(x + t + w x p)."""
    n = len(points)
    jac = np.zeros((3 * n, 6))
    for i, p in enumerate(points - points.mean(axis=0)):
        jac[3 * i : 3 * i + 3, :3] = np.eye(3)
        # w x p = -[p]x w
        jac[3 * i : 3 * i + 3, 3:] = -np.array(
            [[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]]
        )
    sd = np.array([shift_sd_mm] * 3 + [rot_sd_rad] * 3)
    return jac @ np.diag(sd**2) @ jac.T


def test_common_mode_error_does_not_inflate_the_uncertainty() -> None:
    points = deformed_panel("bow", n=40, amplitude_mm=0.5, seed=1, noise_mm=0.02)
    cov = _rigid_covariance(points, shift_sd_mm=0.05, rot_sd_rad=1e-7)
    per_point = np.sqrt(np.diag(cov)).reshape(-1, 3)
    correlated = flatness_uncertainty(points, FAST, covariance_mm2=cov)
    independent = flatness_uncertainty(points, FAST, sigmas_mm=per_point)
    # Same per-point sigmas (>= 50 um); as a rigid motion they leave the flatness unchanged.
    assert correlated.get().u_mm < 1e-5
    assert correlated.get(method="lsq").u_mm < 1e-5
    assert independent.get().u_mm > 0.02
    assert correlated.source == "covariance" and correlated.rank <= 6


def _linear_u(points: np.ndarray, sigma_z: np.ndarray, lsq: bool) -> float:
    """Linear propagation (central differences) of z noise, valid when contacts do not switch."""

    def figure(p: np.ndarray) -> float:
        fit = fit_plane(p)
        return fit.flatness_mm if lsq else minimum_zone(p, fit).flatness_mm

    grad = np.zeros(len(points))
    h = 1e-6
    for i in range(len(points)):
        up, dn = points.copy(), points.copy()
        up[i, 2] += h
        dn[i, 2] -= h
        grad[i] = (figure(up) - figure(dn)) / (2 * h)
    return float(np.sqrt(np.sum((grad * sigma_z) ** 2)))


def test_standard_uncertainty_matches_linear_propagation_when_contacts_are_separated() -> None:
    # Strong bow with 50 um roughness and 1 um noise: the extreme points are unique, the figure is
    # linear in the noise, so the MC standard deviation must equal the propagated one; no bias.
    points = deformed_panel("twist", n=40, amplitude_mm=1.0, seed=2, noise_mm=0.05)
    sig = np.zeros((len(points), 3))
    sig[:, 2] = np.random.default_rng(0).uniform(0.0005, 0.002, len(points))
    res = flatness_uncertainty(
        points, UncertaintyParams(draws=700, seed=1, adaptive=False), sigmas_mm=sig
    )
    for method in ("exact", "lsq"):
        fig = res.get(method=method)  # type: ignore[arg-type]
        expected = _linear_u(points, sig[:, 2], lsq=method == "lsq")
        # 700 draws: the standard deviation is known to 2.7 %; 8 % is three times that.
        assert fig.u_mc_mm == pytest.approx(expected, rel=0.08), method
        assert fig.bias_mm < 0.3 * expected
        assert fig.u_mc_mm <= fig.u_mm < 1.1 * fig.u_mc_mm
        assert fig.ci95_mm[0] < fig.value_mm < fig.ci95_mm[1]
        assert fig.ci95_mm[1] - fig.ci95_mm[0] == pytest.approx(2 * 1.96 * expected, rel=0.15)


def test_noise_bias_is_upwards_and_corrected_interval_sits_below_the_draws() -> None:
    # Nearly flat: many points compete for the extremes, so noise widens the zone.
    points = deformed_panel("bow", n=100, amplitude_mm=0.01, seed=4, noise_mm=0.005)
    sig = np.full((len(points), 3), 0.005)
    fig = flatness_uncertainty(points, FAST, sigmas_mm=sig).get()
    assert fig.bias_mm > 0.5 * fig.u_mm > 0
    assert fig.corrected_mm == pytest.approx(fig.value_mm - fig.bias_mm)
    assert fig.ci95_mm[1] < fig.mc_interval_mm[1]
    assert fig.ci95_mm[0] < fig.corrected_mm < fig.ci95_mm[1]


def test_seeded_and_per_panel() -> None:
    points = deformed_panel("waves", n=50, amplitude_mm=0.3, seed=5, noise_mm=0.01)
    panel = np.where(points[:, 0] < 5000, "A", "B")
    sig = np.full((len(points), 3), 0.003)
    a = flatness_uncertainty(points, FAST, sigmas_mm=sig, panel=panel)
    b = flatness_uncertainty(points, FAST, sigmas_mm=sig, panel=panel)
    c = flatness_uncertainty(
        points, UncertaintyParams(draws=150, seed=4, adaptive=False), sigmas_mm=sig
    )
    assert a == b
    assert a.get().u_mm != c.get().u_mm
    result = evaluate_flatness(points, panel=panel)
    assert result.per_panel is not None
    for label in ("A", "B"):
        fig = a.get(label)
        assert fig.value_mm == pytest.approx(result.per_panel[label].flatness_mm, abs=1e-12)
        assert 0 < fig.u_mm < 0.05
    keys = a.summary_keys("A")
    assert set(keys) >= {"flatness_u_mm", "flatness_ci95_mm", "lsq_flatness_u_mm"}


def test_psd_rule() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(12, 8))
    cov = a @ a.T  # rank 8: four zero eigenvalues, round-off makes some slightly negative
    lam, vec = np.linalg.eigh(cov)
    lam[0] = -1e-12 * lam[-1]
    factor, lam_min, rank = covariance_factor(vec @ np.diag(lam) @ vec.T)
    assert factor.shape == (12, 12) and rank == 8 and lam_min < 0
    np.testing.assert_allclose(factor @ factor.T, cov, atol=1e-9 * lam[-1])
    np.testing.assert_allclose(factor, factor.T, atol=1e-12 * lam[-1])  # the symmetric root

    lam[0] = -1e-4 * lam[-1]
    with pytest.raises(InputError, match="not positive semi-definite"):
        covariance_factor(vec @ np.diag(lam) @ vec.T)
    bad = cov.copy()
    bad[0, 1] += 1.0
    with pytest.raises(InputError, match="not symmetric"):
        covariance_factor(bad)
    points = deformed_panel("bow", n=4, seed=0)
    with pytest.raises(InputError, match="expected"):
        flatness_uncertainty(points, FAST, covariance_mm2=np.eye(5))
    with pytest.raises(InputError, match="sigma z of point 2"):
        sig = np.full((4, 3), 0.01)
        sig[2, 2] = -1
        flatness_uncertainty(points, FAST, sigmas_mm=sig)


def test_draws_do_not_follow_a_rotation_of_degenerate_eigenvectors() -> None:
    # Two equal eigenvalues: any rotation of their eigenvectors is an equally valid eigh result
    # (round-off decides which one BLAS returns); the seeded draws must not depend on it.
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    lam = np.array([0.0, 1.0, 2.0, 2.0, 3.0, 4.0])
    cov = q @ np.diag(lam) @ q.T
    c, s = np.cos(0.7), np.sin(0.7)
    q2 = q.copy()
    q2[:, 2], q2[:, 3] = c * q[:, 2] + s * q[:, 3], -s * q[:, 2] + c * q[:, 3]
    cov2 = q2 @ np.diag(lam) @ q2.T  # the same matrix up to round-off
    np.testing.assert_allclose(cov, cov2, atol=1e-14)
    f1, _, _ = covariance_factor(cov)
    f2, _, _ = covariance_factor(cov2)
    root = q @ np.diag(np.sqrt(lam)) @ q.T  # the unique symmetric root, whichever basis
    np.testing.assert_allclose(f1, root, atol=1e-12)
    np.testing.assert_allclose(f2, root, atol=1e-12)
    z = np.random.default_rng(0).standard_normal((4, 6))
    np.testing.assert_allclose(z @ f1.T, z @ f2.T, atol=1e-12)


def bowed_grid(amplitude_mm: float = 0.25) -> np.ndarray:
    """96 targets (12 x 8 grid, 2 m x 1 m) on a cylindrical bow; minimum zone 0.248 mm at 0.25."""
    x, y = np.meshgrid(np.linspace(-1, 1, 12), np.linspace(-1, 1, 8))
    return np.column_stack([1000 * x.ravel(), 500 * y.ravel(), amplitude_mm * x.ravel() ** 2])


TRUE_BOW_MM = 0.24793388429752072


def test_noise_dominated_interval_does_not_collapse_to_zero() -> None:
    # Issue 21's wrong PASS: 0.1 mm noise on a 0.25 mm bow; the bias estimate exceeds the figure
    # and the old rule clipped both ends at 0: [0, 0] passed a 0.01 mm tolerance.
    truth = bowed_grid()
    assert minimum_zone(truth).flatness_mm == pytest.approx(TRUE_BOW_MM, abs=1e-12)
    sig = np.full(truth.shape, 0.1)
    dominated = []
    for seed in range(3):
        measured = truth + np.random.default_rng(seed).normal(0.0, 0.1, truth.shape)
        fig = flatness_uncertainty(measured, FAST, sigmas_mm=sig).get()
        lo, hi = fig.ci95_mm
        dominated.append(fig.noise_dominated)
        if fig.noise_dominated:  # the corrected interval reached 0: [0, raw + U at least]
            assert lo == 0.0, fig
            assert hi >= fig.value_mm + 2 * fig.u_mm - 1e-12, fig
        assert lo <= fig.corrected_mm <= hi
        assert lo <= TRUE_BOW_MM <= hi, fig
        assert hi > 0.1, fig  # nowhere near a 0.01 mm tolerance
    assert dominated == [True, False, False]  # seed 0's bias estimate reaches the figure


def test_inflated_covariance_gives_a_wide_interval_not_a_point() -> None:
    # Issue 21: a rig covariance inflated 1e6 x gave u ~ 50 mm and PASS for a 1.04 mm panel.
    truth = bowed_grid(1.04 / TRUE_BOW_MM * 0.25)
    cov = np.eye(3 * len(truth)) * 0.005**2 * 1e6
    measured = truth + np.random.default_rng(0).normal(0.0, 0.005, truth.shape)
    fig = flatness_uncertainty(measured, FAST, covariance_mm2=cov).get()
    assert fig.u_mm > 5.0
    assert fig.ci95_mm[0] == 0.0 and fig.ci95_mm[1] > fig.value_mm + 2 * fig.u_mm - 1e-9
