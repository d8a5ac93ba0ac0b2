from __future__ import annotations

import numpy as np
import pytest
from flatness_cases import (
    brute_force_flatness,
    deformed_panel,
    pose,
    random_rotation,
    slab_2_plus_2,
    slab_3_plus_1,
    tilt,
)

from ivmp_core.flatness.convex_hull import convex_hull_frame
from ivmp_core.flatness.minimum_zone import chebyshev_zone, facet_vertex_pairs, minimum_zone
from ivmp_core.flatness.plane_fit import fit_plane, to_plane_frame

# The constructed sets span 10 m: 1e-12 mm is a few ulps of their coordinates.
EXACT = 1e-10


def facet_only(points: np.ndarray) -> float:
    fit = fit_plane(points)
    hull = convex_hull_frame(to_plane_frame(points, fit))
    assert hull is not None
    return float(facet_vertex_pairs(hull)[0].min())


def parallel(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two lines, rad."""
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), abs(float(a @ b))))


@pytest.mark.parametrize("seed", range(4))
def test_three_plus_one_known_zone(seed: int) -> None:
    case = slab_3_plus_1(seed, rotation=random_rotation(seed), shift_mm=np.array([1e4, -1e4, 1e4]))
    zone = minimum_zone(case.points_mm)
    assert zone.flatness_mm == pytest.approx(case.flatness_mm, abs=EXACT)
    assert zone.kind == "facet-vertex"
    assert {zone.contact_upper, zone.contact_lower} == {case.upper, case.lower}
    assert parallel(zone.normal, case.normal) < 1e-12
    # Plane positions are along the normal in the input frame, ~2e4 mm: a few ulps there.
    assert zone.upper_mm - zone.lower_mm == pytest.approx(zone.flatness_mm, abs=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_two_plus_two_known_zone_where_facets_are_wrong(seed: int) -> None:
    case = slab_2_plus_2(seed, rotation=random_rotation(10 + seed), shift_mm=np.array([1e4] * 3))
    zone = minimum_zone(case.points_mm)
    assert zone.flatness_mm == pytest.approx(case.flatness_mm, abs=EXACT)
    assert zone.kind == "edge-edge"
    assert {zone.contact_upper, zone.contact_lower} == {case.upper, case.lower}
    assert parallel(zone.normal, case.normal) < 1e-12
    # A facet-only search is measurably wrong here, so this test would catch one.
    assert facet_only(case.points_mm) > case.flatness_mm * 1.01


def test_regular_tetrahedron_is_an_edge_edge_minimum() -> None:
    corners = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    rng = np.random.default_rng(3)
    inside = rng.dirichlet(np.ones(4), size=200) @ corners * 0.95
    zone = minimum_zone(np.vstack([inside, corners]))
    # Opposite edges of a regular tetrahedron of edge a are a / sqrt(2) apart; faces are higher.
    assert zone.flatness_mm == pytest.approx(2.0, abs=1e-12)
    assert zone.kind == "edge-edge"
    assert facet_only(np.vstack([inside, corners])) == pytest.approx(4 / np.sqrt(3), abs=1e-12)


def test_step_with_gap_matches_parallelogram_width() -> None:
    # Two levels 0.8 mm apart with a gap 2g between them: the zone tilts along the slanted
    # sides of the profile's parallelogram, width h (L - g) / sqrt((L + g)^2 + h^2).
    h, half, g = 0.8, 5000.0, 500.0
    x = np.concatenate([np.linspace(-half, -g, 40), np.linspace(g, half, 40)])
    y = np.linspace(-1250.0, 1250.0, 6)
    xx, yy = np.meshgrid(x, y)
    zz = np.where(xx > 0, h, 0.0)
    pts = np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])
    expected = h * (half - g) / np.sqrt((half + g) ** 2 + h**2)
    for rotation in (np.eye(3), tilt(30.0, "y"), random_rotation(5)):
        zone = minimum_zone(pose(pts, rotation, np.array([1e4, 2e4, -1e4])))
        assert zone.flatness_mm == pytest.approx(expected, abs=EXACT)
    assert expected < h * 0.82  # the zone is really tilted, not the step height


def test_saddle_and_bow_grids() -> None:
    a, b, k = 5000.0, 1250.0, 0.7
    xx, yy = np.meshgrid(np.linspace(-a, a, 21), np.linspace(-b, b, 9))
    saddle = np.column_stack([xx.ravel(), yy.ravel(), (k * xx * yy / (a * b)).ravel()])
    bow = np.column_stack([xx.ravel(), yy.ravel(), (k * ((xx / a) ** 2 + (yy / b) ** 2)).ravel()])
    s = minimum_zone(pose(saddle, tilt(30.0), np.array([1e4, 0.0, 0.0])))
    assert s.flatness_mm == pytest.approx(2 * k, abs=EXACT)
    assert s.kind == "edge-edge"
    assert minimum_zone(bow).flatness_mm == pytest.approx(2 * k, abs=EXACT)


@pytest.mark.parametrize("kind", ["bow", "twist", "waves", "dent", "mix"])
@pytest.mark.parametrize("seed", [0, 1])
def test_panels_agree_with_brute_force_and_lp(kind: str, seed: int) -> None:
    pts = deformed_panel(kind, seed=seed, noise_mm=0.01 * seed)
    zone = minimum_zone(pts)
    assert zone.flatness_mm == pytest.approx(brute_force_flatness(pts), abs=1e-12)
    lp = chebyshev_zone(pts[zone.hull_vertices], fit_plane(pts).normal)
    assert abs(lp.flatness_mm - zone.flatness_mm) <= 1e-9
    assert zone.flatness_mm <= fit_plane(pts).flatness_mm + 1e-12


@pytest.mark.parametrize("seed", range(6))
def test_arbitrary_blobs_agree_with_brute_force(seed: int) -> None:
    # Not flat at all: arcs cross the equator and facets face every way.
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(150, 3)) * rng.uniform(0.5, 3.0, 3)
    assert minimum_zone(pts).flatness_mm == pytest.approx(brute_force_flatness(pts), abs=1e-12)


def test_invariance_to_pose_permutation_and_duplicates() -> None:
    pts = deformed_panel("mix", seed=4)
    ref = minimum_zone(pts)
    for seed in range(3):
        rot = random_rotation(20 + seed)
        moved = minimum_zone(pose(pts, rot, np.array([1e4, -3e3, 7e3])))
        assert moved.flatness_mm == pytest.approx(ref.flatness_mm, abs=1e-9)
        assert parallel(moved.normal, rot @ ref.normal) < 1e-9
    perm = np.random.default_rng(1).permutation(len(pts))
    shuffled = minimum_zone(pts[perm])
    assert shuffled.flatness_mm == pytest.approx(ref.flatness_mm, abs=1e-12)
    assert set(perm[list(shuffled.contact_upper + shuffled.contact_lower)]) == set(
        ref.contact_upper + ref.contact_lower
    )
    dup = np.vstack([pts, pts[:50], pts[list(ref.contact_upper)]])
    assert minimum_zone(dup).flatness_mm == pytest.approx(ref.flatness_mm, abs=1e-12)


@pytest.mark.parametrize("angle_deg", [30.0, 89.0, 89.999, 90.0])
def test_tilted_and_vertical_planes(angle_deg: float) -> None:
    case = slab_2_plus_2(7)
    rot = tilt(angle_deg, "x") @ tilt(17.0, "z")
    zone = minimum_zone(pose(case.points_mm, rot, np.array([-1e4, 1e4, 1e4])))
    assert zone.flatness_mm == pytest.approx(case.flatness_mm, abs=EXACT)
    assert parallel(zone.normal, rot @ case.normal) < 1e-12


def test_coplanar_set_has_zero_zone() -> None:
    xx, yy = np.meshgrid(np.linspace(0, 100, 7), np.linspace(0, 50, 5))
    flat = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, 3.0)])
    zone = minimum_zone(flat)
    assert zone.flatness_mm == 0.0
    assert zone.kind == "coplanar"
    assert abs(zone.normal[2]) == 1.0
    # Posed at 1e4 mm, rounding leaves ~1e-12 mm of "flatness": still a sub-nm answer.
    posed = minimum_zone(pose(flat, tilt(40.0), np.array([1e4, 1e4, 1e4])))
    assert posed.flatness_mm < 1e-10


def test_certificate_satisfies_optimality_condition() -> None:
    # 3 + 1: the lower point's foot lies inside the upper triangle; 2 + 2: the segments cross.
    for pts in (deformed_panel(k, seed=2) for k in ("bow", "twist", "waves", "dent")):
        z = minimum_zone(pts)
        n = z.normal
        e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        up = [np.array([pts[i] @ e1, pts[i] @ e2]) for i in z.contact_upper]
        lo = [np.array([pts[i] @ e1, pts[i] @ e2]) for i in z.contact_lower]
        if z.kind == "facet-vertex":
            tri, foot = (up, lo[0]) if len(up) == 3 else (lo, up[0])
            m = np.column_stack([tri[1] - tri[0], tri[2] - tri[0]])
            lam = np.linalg.solve(m, foot - tri[0])
            assert lam.min() >= -1e-9 and lam.sum() <= 1 + 1e-9
        else:
            m = np.column_stack([up[1] - up[0], lo[0] - lo[1]])
            s, t = np.linalg.solve(m, lo[0] - up[0])
            assert -1e-9 <= s <= 1 + 1e-9 and -1e-9 <= t <= 1 + 1e-9
        d = pts @ n
        for i in z.contact_upper:
            assert d[i] == pytest.approx(d.max(), abs=1e-9)
        for i in z.contact_lower:
            assert d[i] == pytest.approx(d.min(), abs=1e-9)


def test_lp_re_solve_converges_from_a_poor_start() -> None:
    pts = deformed_panel("twist", seed=3)
    zone = minimum_zone(pts)
    start = fit_plane(pts).normal + np.array([0.02, -0.01, 0.0])
    lp = chebyshev_zone(pts[zone.hull_vertices], start / np.linalg.norm(start))
    assert abs(lp.flatness_mm - zone.flatness_mm) <= 1e-9
    assert lp.iterations >= 2
