"""The plate campaign's expected dot error and covariance, and the prediction's flatness u."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.calibration.binocular import CENTRING_FLOOR_PX
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
from ivmp_core.geometry.camera_model import PROFILES, default_rig
from ivmp_core.planning.network_design import PredictionParams, predicted_u_mm
from ivmp_core.planning.plate_campaign import expected_calibration_covariance, plate_dot_sigma_px
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams


def test_plate_dot_sigma_follows_the_dot_size_and_the_measured_residual() -> None:
    rig, plate, views = default_rig(), PlateParams(), ViewParams()
    honest = PredictionParams(plate_sigma_factor=1.0)
    full = plate_dot_sigma_px(rig, plate, views, honest)
    # The calibrate stage's residual on the rendered full-resolution plate: 0.0035 px per
    # coordinate (demo seed 5; rms_px 0.0049 / sqrt 2), not the 0.02 px once assumed.
    assert full == pytest.approx(0.0035, rel=0.12)
    assert plate_dot_sigma_px(rig, plate, views, PredictionParams()) == pytest.approx(full)
    # Binned cameras see the dots smaller: the sqrt law of an edge fit
    binned = rig.binned(PROFILES["quick"].binning)
    quick = plate_dot_sigma_px(binned, plate, views.model_copy(update={"n_views": 10}), honest)
    assert quick == pytest.approx(0.0074, rel=0.12)  # quick demo seeds 1-4: 0.0070-0.0073
    fixed = PredictionParams(plate_sigma_px=0.01, plate_sigma_factor=1.0)
    assert plate_dot_sigma_px(rig, plate, views, fixed) == 0.01


def test_expected_calibration_covariance_scales_with_the_dot_sigma() -> None:
    rig, plate, views = default_rig(), PlateParams(), ViewParams(n_views=6)
    one = expected_calibration_covariance(rig, plate, views, 0.004, centring_floor_px=0.0)
    two = expected_calibration_covariance(rig, plate, views, 0.008, centring_floor_px=0.0)
    d1, d2 = np.diag(one), np.diag(two)
    keep = d1 > 0
    np.testing.assert_allclose(d2[keep] / d1[keep], 4.0, rtol=1e-6)
    # The calibrate stage's centring floor is added in quadrature, as the stage adds it.
    floored = np.diag(expected_calibration_covariance(rig, plate, views, 0.004))
    factor = (0.004**2 + CENTRING_FLOOR_PX**2) / 0.004**2
    np.testing.assert_allclose(floored[keep] / d1[keep], factor, rtol=1e-3)


@pytest.mark.slow  # 12000 minimum zones: about a minute on an idle core
def test_predicted_u_covers_the_error_of_the_corrected_estimate() -> None:
    """About the noise-free truth the Monte Carlo's bias is the measurement's own, and the
    prediction's bias term is U_BIAS_FRACTION of it, as flatness v7 carries it: the predicted u
    covers the RMS error (about the truth) of the flatness stage's bias-corrected estimate over
    repeated noisy measurements, on the safe side by less than 1.35x (a bowed 8 x 5 grid, 5 um
    noise, so that the bias dominates: the corrected estimate keeps about half of it, which
    the u_bias term is there to cover; its spread alone is half the prediction)."""
    x, y = np.meshgrid(np.linspace(-2000, 2000, 8), np.linspace(-600, 600, 5))
    z = 0.01 * (x / 2000) ** 2
    truth = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    sigma = 0.005
    cov = np.diag(np.tile([1e-6, 1e-6, sigma**2], len(truth)))
    fixed = UncertaintyParams(draws=400, seed=1, adaptive=False)
    fig = flatness_uncertainty(truth, fixed, covariance_mm2=cov).get("all", "exact")
    predicted = predicted_u_mm(fig)
    rng = np.random.default_rng(7)
    errors = []
    for k in range(60):
        noisy = truth + rng.normal(size=truth.shape) * np.sqrt(np.diag(cov)).reshape(-1, 3)
        params = UncertaintyParams(draws=200, seed=k, adaptive=False)
        est = flatness_uncertainty(noisy, params, covariance_mm2=cov).get("all", "exact")
        errors.append(est.corrected_mm - fig.value_mm)
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert 1.0 < predicted / rms < 1.35  # measured 1.29: never below the error
    # The stage's own u on the noise-free truth (bias / (sqrt 2 - 1)) overstates it
    assert fig.u_mm > predicted
