"""The adjustment's eccentricity correction on observation-level data whose image points are the
targets' image centroids (what extraction measures), not the images of their 3D centres."""

from __future__ import annotations

import numpy as np
import pytest
from adjust_sim import Case, errors, initial, make_case, noisy

from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.bundle_adjustment import adjust
from ivmp_core.photogrammetry.colmap_model import build_model, to_network
from ivmp_core.photogrammetry.network_eccentricity import local_normals, network_eccentricity


@pytest.fixture(scope="module")
def case() -> Case:
    return make_case()


def test_predicted_eccentricity_matches_the_simulated_one(case: Case) -> None:
    """At the true geometry the prediction (normals from the neighbours, radii from the
    measured semi-major axes) equals the simulator's centroid minus projected centre."""
    poses, pts = initial(case, seed=1, pose_mm=0.0, point_mm=0.0, rot_deg=0.0)
    model = build_model(case.rig, case.images, poses, case.tracks, pts, case.observations)
    net, _, _ = to_network(model, case.rig)
    semi = case.observations["semi_major_px"].to_numpy()[model.obs["obs_index"]]
    got = network_eccentricity(net, semi)
    want = (case.truth_uv - case.projected_uv)[model.obs["obs_index"]]
    assert np.median(np.linalg.norm(want, axis=1)) > 0.004  # there is something to correct
    assert np.abs(got.bias_px - want).max() < 2e-3
    assert got.corrected.all()
    # Radii measured from the images: the scene's targets are 12 mm (TargetParams default).
    assert np.nanmedian(got.radius_mm) == pytest.approx(6.0, rel=0.02)


def test_a_point_off_its_neighbours_plane_is_left_uncorrected() -> None:
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(6.0), np.arange(5.0)), -1).reshape(-1, 2) * 300
    pts = np.column_stack([grid, rng.normal(0, 0.2, len(grid))])
    pts[12, 2] = 400.0  # a stand-off target among panel targets
    normal, planar = local_normals(pts)
    # The stand-off target, and the neighbours whose plane it spoils, get no correction.
    assert not planar[12] and planar[[5, 23, 29]].all()
    assert np.abs(normal[planar][:, 2]).min() > 0.999


def test_correction_removes_the_systematic_error(case: Case) -> None:
    """Over four noise seeds the per-point mean error (the systematic part) in x, where the
    eccentricity acts most, drops by more than half; the total RMSE does not grow."""
    poses, pts = initial(case, seed=1)
    runs: dict[int, list[np.ndarray]] = {0: [], 2: []}
    for seed in range(4):
        obs = noisy(case, 500 + seed, 0.015)
        for passes in runs:
            params = AdjustParams(eccentricity_passes=passes, compute_covariance=False)
            r = adjust(obs, case.images, case.rig, poses, case.tracks, pts, case.bars, params)
            runs[passes].append(errors(case, r.points3d))
    plain, fixed = np.array(runs[0]), np.array(runs[2])
    systematic = {k: np.sqrt((np.mean(v, axis=0) ** 2).mean(axis=0)) for k, v in runs.items()}
    assert systematic[2][0] < 0.5 * systematic[0][0], systematic
    assert np.all(np.sqrt((fixed**2).mean(axis=(0, 1))) <= np.sqrt((plain**2).mean(axis=(0, 1))))


def test_radius_from_blurred_axes_is_corrected(case: Case) -> None:
    """Axes measured on a blurred image (each shortened by the curved edge's blur shift for a
    2.5 px edge width) give the targets' true 6 mm radius once the edge width is passed, and a
    radius short by more than 1 % (a bias under-corrected by twice that) without it."""
    poses, pts = initial(case, seed=1, pose_mm=0.0, point_mm=0.0, rot_deg=0.0)
    model = build_model(case.rig, case.images, poses, case.tracks, pts, case.observations)
    net, _, _ = to_network(model, case.rig)
    rows = model.obs["obs_index"]
    a = case.observations["semi_major_px"].to_numpy()[rows]
    b = case.observations["semi_minor_px"].to_numpy()[rows]
    width = np.full(len(a), 2.5)
    s2 = (width / np.sqrt(2 * np.pi)) ** 2
    a_seen, b_seen = a - s2 * a / (2 * b**2), b - s2 * b / (2 * a**2)
    plain = network_eccentricity(net, a_seen)
    fixed = network_eccentricity(net, a_seen, semi_minor_px=b_seen, edge_width_px=width)
    assert np.nanmedian(plain.radius_mm) < 0.99 * 6.0
    assert np.nanmedian(fixed.radius_mm) == pytest.approx(6.0, rel=0.005)
    true = network_eccentricity(net, a)
    assert np.abs(fixed.bias_px - true.bias_px).max() < 0.1 * np.abs(true.bias_px).max()
