from __future__ import annotations

import numpy as np
import pytest
from flatness_cases import deformed_panel, pose, random_rotation
from pydantic import ValidationError

from ivmp_core.flatness.de_pso import DePsoParams, de_pso, flatness_error
from ivmp_core.flatness.minimum_zone import minimum_zone
from ivmp_core.flatness.plane_fit import fit_plane


def test_defaults_and_validation() -> None:
    p = DePsoParams()
    assert (p.population, p.generations, p.F, p.CR, p.w, p.c1, p.c2, p.seed) == (
        30,
        1000,
        0.5,
        0.9,
        0.3,
        0.5,
        0.5,
        0,
    )
    assert p.mutation == "current-rand/1" and p.renormalise and p.on_hull
    with pytest.raises(ValidationError):
        DePsoParams(populaton=30)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        DePsoParams(population=3)
    with pytest.raises(ValidationError):
        DePsoParams(CR=1.5)
    with pytest.raises(ValidationError):
        p.population = 5


def test_flatness_error_is_eq_12_and_scale_invariant() -> None:
    pts = deformed_panel("twist", seed=1)
    n = np.array([[0.0, 0.0, 1.0], [1e-4, -2e-4, 1.0]])
    d = pts @ n[1] / np.linalg.norm(n[1])
    got = flatness_error(np.vstack([n, -3.0 * n]), pts)
    assert got[0] == pytest.approx(np.ptp(pts[:, 2]), abs=1e-12)
    assert got[1] == pytest.approx(d.max() - d.min(), abs=1e-12)
    assert got[2:] == pytest.approx(got[:2], abs=1e-12)


@pytest.mark.parametrize("kind", ["bow", "twist", "waves", "dent", "mix"])
@pytest.mark.parametrize("panel_seed", [0, 1])
def test_defaults_reach_the_exact_zone(kind: str, panel_seed: int) -> None:
    pts = deformed_panel(kind, seed=panel_seed, noise_mm=0.005 * panel_seed)
    fit = fit_plane(pts)
    zone = minimum_zone(pts, fit)
    for seed in range(3):
        r = de_pso(pts[zone.hull_vertices], DePsoParams(seed=seed), fit)
        assert 0.0 <= r.flatness_mm - zone.flatness_mm <= 1e-6, (kind, seed)
        # Its normal is a real plane normal of the whole set with that width.
        d = pts @ r.normal
        assert d.max() - d.min() == pytest.approx(r.flatness_mm, abs=1e-9)


def test_pose_does_not_matter() -> None:
    pts = pose(deformed_panel("waves", seed=3), random_rotation(4), np.array([1e4, 1e4, -1e4]))
    zone = minimum_zone(pts)
    r = de_pso(pts[zone.hull_vertices], DePsoParams(seed=1), fit_plane(pts))
    assert 0.0 <= r.flatness_mm - zone.flatness_mm <= 1e-6


def test_determinism_and_history() -> None:
    pts = deformed_panel("mix", seed=5)
    zone = minimum_zone(pts)
    a = de_pso(pts[zone.hull_vertices], DePsoParams(seed=7))
    b = de_pso(pts[zone.hull_vertices], DePsoParams(seed=7))
    c = de_pso(pts[zone.hull_vertices], DePsoParams(seed=8))
    assert a.flatness_mm == b.flatness_mm
    assert np.array_equal(a.history_mm, b.history_mm) and np.array_equal(a.normal, b.normal)
    assert not np.array_equal(a.history_mm[:20], c.history_mm[:20])
    assert a.history_mm.shape == (a.iterations,)
    assert np.all(np.diff(a.history_mm) <= 0.0)
    assert a.history_mm[-1] == a.flatness_mm
    assert a.evaluations == 30 * (a.iterations + 1)


def test_tolerance_stops_early_and_generations_cap() -> None:
    pts = deformed_panel("bow", seed=2)
    early = de_pso(pts, DePsoParams(tolerance_mm=1e-2))
    assert early.iterations < 100
    capped = de_pso(pts, DePsoParams(generations=5, tolerance_mm=0.0))
    assert capped.iterations == 5 and capped.history_mm.shape == (5,)


def test_hull_and_all_points_share_the_optimum() -> None:
    pts = deformed_panel("dent", n=3000, seed=6, noise_mm=0.01)
    fit = fit_plane(pts)
    zone = minimum_zone(pts, fit)
    assert len(zone.hull_vertices) < len(pts) / 5
    on_hull = de_pso(pts[zone.hull_vertices], DePsoParams(seed=2), fit)
    on_all = de_pso(pts, DePsoParams(seed=2), fit)
    assert on_hull.flatness_mm - zone.flatness_mm <= 1e-6
    assert on_all.flatness_mm - zone.flatness_mm <= 1e-6


def test_rand_1_variant_runs_and_converges() -> None:
    pts = deformed_panel("twist", seed=2)
    zone = minimum_zone(pts)
    r = de_pso(pts[zone.hull_vertices], DePsoParams(mutation="rand/1", seed=3))
    assert r.flatness_mm - zone.flatness_mm <= 1e-5
