"""Deformation fields: peak |deviation| equals the configured amplitude exactly."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.simulation.deformation import DeformationParams, build_deformation

ONE_PANEL = np.array([[0.0, 10000.0, 0.0, 2500.0]])
TWO_PANELS = np.array([[0.0, 4990.0, 0.0, 2500.0], [5010.0, 10000.0, 0.0, 2500.0]])
KINDS = ["bow", "twist", "waves", "dent", "random"]


def _dense_peak(defo, panels):
    peak = 0.0
    for u0, u1, v0, v1 in panels:
        gu, gv = np.meshgrid(np.linspace(u0, u1, 1001), np.linspace(v0, v1, 251))
        peak = max(peak, float(np.abs(defo.deviation(gu, gv)).max()))
    return peak


@pytest.mark.parametrize("panels", [ONE_PANEL, TWO_PANELS], ids=["one", "two"])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("amplitude", [1.0, -0.35])
def test_peak_deviation_is_the_amplitude(kind, panels, amplitude):
    defo = build_deformation(
        DeformationParams(kind=kind, amplitude_mm=amplitude, seed=5), 10000.0, 2500.0, panels
    )
    # Attained exactly, with the configured sign, somewhere on a panel ...
    assert defo.deviation(*defo.peak_uv_mm) == pytest.approx(amplitude, abs=1e-12)
    u, v = defo.peak_uv_mm
    assert any(u0 <= u <= u1 and v0 <= v <= v1 for u0, u1, v0, v1 in panels)
    # ... and never exceeded on a dense grid.
    assert _dense_peak(defo, panels) <= abs(amplitude) * (1 + 1e-9)


def test_shapes_are_what_their_names_say():
    p = dict(length_mm=10000.0, width_mm=2500.0, panels_uv=ONE_PANEL)
    bow = build_deformation(DeformationParams(kind="bow"), **p)
    assert bow.deviation(5000.0, 300.0) == pytest.approx(1.0)
    assert bow.deviation(0.0, 1000.0) == pytest.approx(0.0, abs=1e-12)
    twist = build_deformation(DeformationParams(kind="twist"), **p)
    corners = [twist.deviation(u, v) for u, v in ((0, 0), (10000, 2500), (0, 2500), (10000, 0))]
    np.testing.assert_allclose(np.abs(corners), 1.0)
    assert corners[0] * corners[2] < 0
    dent = build_deformation(DeformationParams(kind="dent", sigma_mm=200.0), **p)
    assert dent.deviation(5000.0, 1250.0) == pytest.approx(1.0)
    assert abs(dent.deviation(5000.0 + 1000.0, 1250.0)) < 1e-5
    waves = build_deformation(DeformationParams(kind="waves", wavelength_mm=2000.0), **p)
    assert waves.deviation(6000.0, 700.0) == pytest.approx(waves.deviation(4000.0, 700.0))
    none = build_deformation(DeformationParams(kind="none"), **p)
    assert none.deviation(1.0, 2.0) == 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_matches_finite_differences(kind):
    defo = build_deformation(DeformationParams(kind=kind, seed=2), 10000.0, 2500.0, ONE_PANEL)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 10000, 20), rng.uniform(0, 2500, 20)
    h = 1e-3
    gu, gv = defo.gradient(u, v)
    np.testing.assert_allclose(
        gu, (defo.deviation(u + h, v) - defo.deviation(u - h, v)) / (2 * h), atol=1e-9
    )
    np.testing.assert_allclose(
        gv, (defo.deviation(u, v + h) - defo.deviation(u, v - h)) / (2 * h), atol=1e-9
    )


def test_random_field_is_seeded():
    p = dict(length_mm=10000.0, width_mm=2500.0, panels_uv=ONE_PANEL)
    a = build_deformation(DeformationParams(kind="random", seed=1), **p)
    b = build_deformation(DeformationParams(kind="random", seed=1), **p)
    c = build_deformation(DeformationParams(kind="random", seed=2), **p)
    uv = (np.linspace(0, 10000, 50), np.linspace(0, 2500, 50))
    np.testing.assert_array_equal(a.deviation(*uv), b.deviation(*uv))
    assert not np.allclose(a.deviation(*uv), c.deviation(*uv))


def test_vanishing_shape_is_rejected():
    params = DeformationParams(kind="dent", center_u_mm=1e6, center_v_mm=1e6, sigma_mm=10.0)
    with pytest.raises(InputError, match="zero everywhere"):
        build_deformation(params, 10000.0, 2500.0, ONE_PANEL)
