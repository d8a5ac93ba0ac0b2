from __future__ import annotations

import numpy as np
import pytest
from flatness_cases import pose, random_rotation, tilt

from ivmp_core.flatness.plane_fit import fit_plane, orient_normal, signed_distances, to_plane_frame


def checkerboard(d: float = 0.05) -> np.ndarray:
    """A grid whose heights +-d are uncorrelated with x and y and have zero mean, so the LSQ
    plane is exactly z = 0 and the LSQ peak-to-valley exactly 2 d."""
    xx, yy = np.meshgrid(np.arange(10) * 100.0, np.arange(6) * 50.0)
    zz = np.where((np.arange(10)[None, :] + np.arange(6)[:, None]) % 2 == 0, d, -d)
    return np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])


def test_known_lsq_plane_and_peak_to_valley() -> None:
    fit = fit_plane(checkerboard())
    assert fit.normal == pytest.approx([0.0, 0.0, 1.0], abs=1e-15)
    assert fit.flatness_mm == pytest.approx(0.1, abs=1e-14)
    assert np.abs(fit.deviations_mm) == pytest.approx(np.full(60, 0.05), abs=1e-14)
    assert fit.rms_mm == pytest.approx(0.05, abs=1e-14)
    assert fit.centroid_mm == pytest.approx([450.0, 125.0, 0.0], abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_pose_and_large_offsets_do_not_change_the_fit(seed: int) -> None:
    rot = random_rotation(seed)
    shift = np.array([1e4, -1e4, 1e4])
    fit = fit_plane(pose(checkerboard(), rot, shift))
    assert fit.flatness_mm == pytest.approx(0.1, abs=1e-11)
    assert abs(float(fit.normal @ (rot @ [0.0, 0.0, 1.0]))) == pytest.approx(1.0, abs=1e-15)
    assert fit.normal[2] >= 0.0
    local = to_plane_frame(pose(checkerboard(), rot, shift), fit)
    assert local.mean(axis=0) == pytest.approx(np.zeros(3), abs=1e-9)
    assert np.abs(local[:, 2]) == pytest.approx(np.full(60, 0.05), abs=1e-10)
    assert fit.plane_from_input @ fit.plane_from_input.T == pytest.approx(np.eye(3), abs=1e-15)
    assert np.linalg.det(fit.plane_from_input) == pytest.approx(1.0, abs=1e-14)


def test_normal_orientation_convention() -> None:
    assert orient_normal(np.array([0.0, 0.1, -1.0]))[2] > 0.0
    assert orient_normal(np.array([0.3, -1.0, 0.0]))[1] > 0.0  # vertical plane: +y
    assert orient_normal(np.array([-1.0, 0.0, 0.0]))[0] > 0.0
    ref = np.array([0.0, 0.0, -1.0])
    assert orient_normal(np.array([0.0, 0.0, 1.0]), ref)[2] < 0.0
    vertical = fit_plane(pose(checkerboard(), tilt(90.0, "x"), np.zeros(3)))
    assert vertical.normal == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)


def test_signed_distances_sign_and_value() -> None:
    pts = np.array([[0.0, 0.0, 2.0], [1.0, 1.0, -1.0]])
    d = signed_distances(pts, np.array([0.0, 0.0, 1.0]), 0.5)
    assert d == pytest.approx([1.5, -1.5], abs=0.0)
