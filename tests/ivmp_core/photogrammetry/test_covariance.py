"""Full-marginal, inner-constraint point covariance: Jacobian, datum, Monte Carlo validity."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from adjust_sim import Case, errors, initial, make_case, noisy

from ivmp_core.geometry.kinematics import rotation_from_rotvec
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.bundle_adjustment import adjust
from ivmp_core.photogrammetry.colmap_model import build_model, to_network
from ivmp_core.photogrammetry.covariance import datum_basis, network_covariance
from ivmp_core.photogrammetry.network import INTRINSIC_NAMES, Network, jacobian

NOISE_PX = 0.015


@pytest.fixture(scope="module")
def case() -> Case:
    return make_case()


def _network(case: Case, free: tuple[str, ...] = (), sensor: bool = False) -> Network:
    poses, pts = initial(case, seed=1, pose_mm=0.0, point_mm=0.0, rot_deg=0.0)
    model = build_model(case.rig, case.images, poses, case.tracks, pts, noisy(case, 3, NOISE_PX))
    net, _, _ = to_network(model, case.rig, (free, free), sensor)
    return net


def _perturbed(net: Network, col: int, h: float) -> Network:
    n2 = copy.deepcopy(net)
    if col < n2.sensor_col0:
        f, k = divmod(col, 6)
        d = np.zeros(6)
        d[k] = h
        rot = rotation_from_rotvec(d[:3])
        n2.R[f] = rot @ n2.R[f]
        n2.t[f] = rot @ n2.t[f] + d[3:]
    elif col < n2.intrinsic_col0:
        d = np.zeros(6)
        d[col - n2.sensor_col0] = h
        rot = rotation_from_rotvec(d[:3])
        s = n2.assistant_from_main.copy()
        s[:3, :3] = rot @ s[:3, :3]
        s[:3, 3] = rot @ s[:3, 3] + d[3:]
        n2.assistant_from_main = s
    elif col < n2.point_col0:
        names = [(c, n) for c in range(2) for n in n2.free_intrinsics[c]]
        cam, name = names[col - n2.intrinsic_col0]
        n2.intrinsics[cam, INTRINSIC_NAMES.index(name)] += h
    else:
        p, k = divmod(col - n2.point_col0, 3)
        n2.X[p, k] += h
    return n2


def test_analytic_jacobian_matches_finite_differences(case: Case) -> None:
    net = _network(case, free=("fx", "cy", "k1", "p2", "k3"), sensor=True)
    jac = jacobian(net)[0].toarray()
    cols = [0, 4, 8, net.sensor_col0, net.sensor_col0 + 5]
    cols += list(range(net.intrinsic_col0, net.point_col0)) + [net.point_col0 + 7, net.n_params - 1]
    for col in cols:
        h = 1e-6 if net.intrinsic_col0 <= col < net.point_col0 else 1e-5
        num = -(jacobian(_perturbed(net, col, h))[1] - jacobian(_perturbed(net, col, -h))[1]) / (
            2 * h
        )
        scale = np.abs(jac[:, col]).max()
        assert scale > 0
        assert np.abs(num - jac[:, col]).max() < 1e-4 * scale, col


def test_inner_constraint_datum_and_marginal_exceeds_conditional(case: Case) -> None:
    net = _network(case)  # at the truth: the covariance does not need the optimum
    bar_ends = {t for b in case.bars for t in (b.target_id_a, b.target_id_b)}
    targets = sorted(set(case.tracks["target_id"]))
    panel = np.array([i for i, t in enumerate(targets) if t not in bar_ends])
    cov = network_covariance(net, np.arange(len(net.uv)), panel, scale_free=False)
    assert cov.datum_defect == 6
    rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
    q = cov.points_mm2[np.ix_(rows, rows)]
    g = datum_basis(net.X[panel], scale=False)
    # No variance along the datum's rigid motions of the panel: the inner constraints hold.
    assert np.abs(g.T @ q @ g).max() < 1e-9 * np.trace(q)
    # Conditional on the poses (what pycolmap reports) is smaller than the marginal.
    jac, _ = jacobian(net)
    n_pts = (jac.T @ jac).toarray()[net.point_col0 :, net.point_col0 :]
    cond = np.array([np.linalg.inv(n_pts[3 * i : 3 * i + 3, 3 * i : 3 * i + 3]) for i in panel])
    cond_var = np.concatenate([np.diag(c) for c in cond]) * cov.sigma0**2
    assert np.mean(np.diag(q)) > 1.03 * np.mean(cond_var)


def test_sigmas_match_monte_carlo_errors(case: Case) -> None:
    """>= 20 observation-level runs: reported sigma / actual RMSE per axis within 0.8-1.25."""
    poses, pts = initial(case, seed=1)
    first = adjust(
        noisy(case, 100, NOISE_PX),
        case.images,
        case.rig,
        poses,
        case.tracks,
        pts,
        case.bars,
        AdjustParams(),
    )
    fast = AdjustParams(compute_covariance=False, weighted_steps=0)
    errs = [errors(case, first.points3d)]
    for seed in range(101, 121):
        r = adjust(
            noisy(case, seed, NOISE_PX),
            case.images,
            case.rig,
            poses,
            case.tracks,
            pts,
            case.bars,
            fast,
        )
        assert r.points3d["target_id"].tolist() == first.points3d["target_id"].tolist()
        errs.append(errors(case, r.points3d))
    rmse = np.sqrt((np.array(errs) ** 2).mean(axis=(0, 1)))
    sigma = np.sqrt((first.points3d[["sx_mm", "sy_mm", "sz_mm"]] ** 2).mean().to_numpy())
    ratio = sigma / rmse
    assert np.all((ratio > 0.8) & (ratio < 1.25)), (sigma, rmse)


# The calibration's uncertainty (consider parameters): a covariance in OpenCV's parameters.
_CAL_STD = np.r_[
    np.tile([0.03, 0.03, 0.04, 0.03, 2e-5, 8e-5, 2e-6, 2e-6, 1e-4], 2), [5e-6] * 3, [5e-3] * 3
]


def _calibration_error(net: Network, e: np.ndarray) -> Network:
    """``net`` with the calibration moved by ``e`` (OpenCV order: intrinsics, rvec, t)."""
    from scipy.spatial.transform import Rotation

    n2 = copy.deepcopy(net)
    n2.intrinsics = n2.intrinsics + e[:18].reshape(2, 9)
    s = n2.assistant_from_main.copy()
    rvec = Rotation.from_matrix(s[:3, :3]).as_rotvec()
    s[:3, :3] = Rotation.from_rotvec(rvec + e[18:21]).as_matrix()
    s[:3, 3] = s[:3, 3] + e[21:24]
    n2.assistant_from_main = s
    return n2


def test_calibration_covariance_maps_opencv_parameters_exactly() -> None:
    """A rank-one covariance e e^T maps to d d^T with d the exact network perturbation of the
    same calibration change, also for a rotation change below cv2.Rodrigues' 1e-5 rad floor."""
    from scipy.spatial.transform import Rotation

    from ivmp_core.photogrammetry.covariance import network_calibration_covariance

    s = np.eye(4)
    s[:3, :3] = Rotation.from_rotvec([0.02, 0.28, -0.01]).as_matrix()
    s[:3, 3] = [-990.0, 3.0, 139.0]
    e = np.zeros(24)
    e[[0, 11, 18, 19, 20, 21, 23]] = [0.03, -0.02, 2e-6, -3e-6, 1e-6, 0.004, -0.006]
    rvec = Rotation.from_matrix(s[:3, :3]).as_rotvec()
    moved = Rotation.from_rotvec(rvec + e[18:21]).as_matrix()
    dtheta = Rotation.from_matrix(moved @ s[:3, :3].T).as_rotvec()
    dt = (s[:3, 3] + e[21:24]) - Rotation.from_rotvec(dtheta).as_matrix() @ s[:3, 3]
    want = np.r_[e[:18], dtheta, dt]
    got = network_calibration_covariance(np.outer(e, e), s)
    assert np.allclose(got, np.outer(want, want), rtol=1e-5, atol=1e-18)


def test_calibration_uncertainty_is_added_and_matches_monte_carlo(case: Case) -> None:
    """The consider term ``S C S^T`` against re-adjustments under calibration errors drawn
    from C: per-axis RMS within 0.75-1.33 of the predicted sigma (25 draws)."""
    from ivmp_core.photogrammetry.network import weighted_refinement

    net = _network(case)
    used = np.arange(len(net.uv))
    weighted_refinement(net, used, 0, 10)
    bar_ends = {t for b in case.bars for t in (b.target_id_a, b.target_id_b)}
    targets = sorted(set(case.tracks["target_id"]))
    panel = np.array([i for i, t in enumerate(targets) if t not in bar_ends])
    cal = np.diag(_CAL_STD**2)
    plain = network_covariance(net, used, panel, scale_free=False)
    full = network_covariance(net, used, panel, scale_free=False, calibration_cov=cal)
    rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
    extra = (full.points_mm2 - plain.points_mm2)[np.ix_(rows, rows)]
    assert np.linalg.eigvalsh(extra).min() > -1e-12 * np.trace(extra)
    # Independent errors (no correlations, unlike a real calibration) dominate the budget.
    assert 0.5 < full.calibration_share < 1.0 and plain.calibration_share == 0.0
    predicted = np.sqrt(np.diag(extra).reshape(-1, 3).mean(axis=0))
    basis, _ = np.linalg.qr(datum_basis(net.X[panel], scale=False))
    rng = np.random.default_rng(8)
    moves = []
    for _ in range(25):
        moved = _calibration_error(net, rng.normal(0.0, _CAL_STD))
        weighted_refinement(moved, used, 0, 10)
        d = (moved.X - net.X)[panel].reshape(-1)
        moves.append((d - basis @ (basis.T @ d)).reshape(-1, 3))
    actual = np.sqrt((np.array(moves) ** 2).mean(axis=(0, 1)))
    assert np.all((actual / predicted > 0.75) & (actual / predicted < 1.33)), (actual, predicted)
