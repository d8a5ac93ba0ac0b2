"""Full-marginal, inner-constraint point covariance: Jacobian, datum, Monte Carlo validity."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from adjust_sim import Case, errors, initial, make_case, noisy

from ivmp_core.geometry.kinematics import rotation_from_rotvec
from ivmp_core.photogrammetry.bundle_adjustment import AdjustParams, adjust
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
