"""Robust ellipse fit: exactness, angle convention, outliers, honest centre covariance."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ivmp_core.targets.ellipse_fit import (
    Ellipse,
    EllipseFitParams,
    ellipse_from_box,
    fit_ellipse_robust,
    geometric_distances,
)

TRUE = Ellipse(50.3, 40.7, 12.0, 7.0, 0.6)


def test_exact_points_give_the_exact_ellipse():
    pts = TRUE.points(np.linspace(0, 2 * np.pi, 90, endpoint=False))
    fit = fit_ellipse_robust(pts)
    assert fit is not None
    e = fit.ellipse
    assert abs(e.u_px - TRUE.u_px) < 1e-4 and abs(e.v_px - TRUE.v_px) < 1e-4
    assert abs(e.semi_major_px - 12.0) < 1e-3 and abs(e.semi_minor_px - 7.0) < 1e-3
    assert abs(e.angle_rad - 0.6) < 1e-4
    assert fit.coverage == 1.0 and fit.inlier_fraction == 1.0


def test_angle_convention_matches_opencv_rotated_rect():
    # Major axis 30 deg from +u towards +v (v down: clockwise on screen).
    e = Ellipse(0.0, 0.0, 10.0, 4.0, math.radians(30))
    p = e.points(np.array([0.0]))[0]
    assert p[0] == pytest.approx(10 * math.cos(math.radians(30)))
    assert p[1] == pytest.approx(10 * math.sin(math.radians(30)))
    box = cv2.fitEllipse(e.points(np.linspace(0, 6.28, 60)).astype(np.float32))
    back = ellipse_from_box(box)
    assert math.degrees(back.angle_rad) == pytest.approx(30.0, abs=0.05)


def test_distances_are_signed_and_exact_for_a_circle():
    circle = Ellipse(0.0, 0.0, 5.0, 5.0, 0.0)
    d = geometric_distances(circle, np.array([[6.0, 0.0], [0.0, -4.0], [3.0, 4.0]]))
    assert d == pytest.approx([1.0, -1.0, 0.0])


def test_outlier_points_are_rejected():
    rng = np.random.default_rng(1)
    pts = TRUE.points(rng.uniform(0, 2 * np.pi, 200)) + rng.normal(0, 0.05, (200, 2))
    pts[:20] += rng.normal(0, 3.0, (20, 2))  # 10 % gross outliers (clutter edges)
    fit = fit_ellipse_robust(pts)
    assert fit is not None
    assert np.hypot(*(fit.ellipse.centre - TRUE.centre)) < 0.02
    assert fit.inliers[20:].mean() > 0.97
    assert fit.inliers[:20].mean() < 0.5


def test_partial_arc_has_low_coverage():
    pts = TRUE.points(np.linspace(0, np.pi, 60))
    fit = fit_ellipse_robust(pts)
    assert fit is not None and fit.coverage < 0.6


def test_too_few_points_returns_none():
    assert fit_ellipse_robust(TRUE.points(np.linspace(0, 6, 5))) is None
    assert fit_ellipse_robust(np.zeros((0, 2))) is None


@pytest.mark.parametrize("correlation_px", [0.0, 2.0])
def test_centre_sigma_matches_monte_carlo_error(correlation_px):
    """White and edge-correlated radial noise: reported sigma within 25 % of the true scatter."""
    rng = np.random.default_rng(7)
    t = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    normals = TRUE.points(t) - TRUE.centre
    errs, sigmas = [], []
    for _ in range(300):
        noise = rng.normal(0, 0.08, t.size)
        if correlation_px:
            kernel = np.exp(-0.5 * (np.arange(-6, 7) / correlation_px) ** 2)
            noise = np.convolve(np.tile(noise, 3), kernel / np.sqrt((kernel**2).sum()), "same")
            noise = noise[t.size : 2 * t.size]
        pts = (
            TRUE.points(t)
            + normals / np.linalg.norm(normals, axis=1, keepdims=True) * noise[:, None]
        )
        fit = fit_ellipse_robust(pts, EllipseFitParams(min_outlier_threshold_px=1.0))
        assert fit is not None
        errs.append(fit.ellipse.centre - TRUE.centre)
        sigmas.append(np.sqrt(np.diag(fit.centre_cov_px2)))
    actual = np.sqrt(np.mean(np.square(errs), axis=0))
    reported = np.sqrt(np.mean(np.square(sigmas), axis=0))
    assert np.all(reported / actual > 0.75) and np.all(reported / actual < 1.33)
