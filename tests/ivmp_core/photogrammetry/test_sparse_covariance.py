"""The factored (sparse) covariance equals the dense bordered inverse on the 191-target network."""

from __future__ import annotations

import numpy as np
import pytest
from adjust_sim import Case, make_case
from test_covariance import _CAL_STD, _network

from ivmp_core.errors import InputError
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
from ivmp_core.photogrammetry.covariance import add_bar_scale_uncertainty, network_covariance
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from ivmp_core.photogrammetry.network import weighted_refinement
from ivmp_core.simulation.scene import SceneParams

MC = UncertaintyParams(draws=200, seed=3)


@pytest.fixture(scope="module")
def case() -> Case:
    return make_case(SceneParams())  # the default scene: 191 panel targets, 4 bar ends


def _setup(case: Case, sensor: bool):
    net = _network(case, sensor=sensor)
    used = np.arange(len(net.uv))
    weighted_refinement(net, used, 0, 10)
    targets = sorted(set(case.tracks["target_id"]))
    ends = {t for b in case.bars for t in (b.target_id_a, b.target_id_b)}
    panel = np.array([i for i, t in enumerate(targets) if t not in ends])
    idx = {t: i for i, t in enumerate(targets)}
    bars = [
        (idx[b.target_id_a], idx[b.target_id_b], b.certified_length_mm, 0.005) for b in case.bars
    ]
    return net, used, panel, bars


def _blocks(cov: np.ndarray) -> np.ndarray:
    return np.array([cov[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(len(cov) // 3)])


class _Basis:
    """A 'generator' whose normals are the unit vectors: draw(_Basis(D), D) is the draw map."""

    def __init__(self, dim: int) -> None:
        self.eye, self.used = np.eye(dim), 0

    def standard_normal(self, shape: tuple[int, ...]) -> np.ndarray:
        if len(shape) == 3:  # (n, P, 3): the per-point normals, draw-major
            k = shape[1] * 3
            out = self.eye[:, self.used : self.used + k].reshape(shape)
        else:  # (k, n)
            k = shape[0]
            out = self.eye[:, self.used : self.used + k].T
        self.used += k
        return out


class _DenseThroughSameNormals:
    """Draws ``C (M^+)^T z`` with the dense path's covariance C and the factored sampler's map
    M and normals z: equal to the factored draws exactly when C = M M^T."""

    def __init__(self, cov: np.ndarray, factored: FactoredCovariance, dim: int) -> None:
        m = factored.draw(_Basis(dim), dim).reshape(dim, -1).T  # (3N, D)
        self.map = cov @ np.linalg.pinv(m, rcond=1e-12).T
        self.factored, self.n_points = factored, factored.n_points
        self.rank, self.min_eigenvalue_mm2 = factored.rank, 0.0

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        record = _Recorder(rng)
        self.factored.draw(record, n)  # the same normals, in the same order
        z = np.hstack([a.reshape(n, -1) if a.ndim == 3 else a.T for a in record.drawn])
        return (z @ self.map.T).reshape(n, self.n_points, 3)


class _Recorder:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self.drawn = rng, []

    def standard_normal(self, shape: tuple[int, ...]) -> np.ndarray:
        self.drawn.append(self.rng.standard_normal(shape))
        return self.drawn[-1]


@pytest.mark.parametrize("sensor", [False, True], ids=["calibrated", "rig-refined+bars"])
def test_factored_equals_dense_blocks_covariance_and_flatness_u(case: Case, sensor: bool) -> None:
    from ivmp_core.photogrammetry.sparse_covariance import (
        add_bar_scale_uncertainty_factored,
        sparse_network_covariance,
    )

    net, used, panel, bars = _setup(case, sensor)
    cal = np.diag(_CAL_STD**2)
    dense = network_covariance(net, used, panel, sensor, cal)
    sparse = sparse_network_covariance(net, used, panel, sensor, cal)
    assert sparse.sigma0 == dense.sigma0 and sparse.redundancy == dense.redundancy
    assert sparse.calibration_share == pytest.approx(dense.calibration_share, rel=1e-9)
    if sensor:
        d_cov = add_bar_scale_uncertainty(dense.points_mm2, net.X, panel, bars)
        factored = add_bar_scale_uncertainty_factored(sparse.points, net.X, panel, bars)
    else:
        rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
        d_cov = dense.points_mm2[np.ix_(rows, rows)]
        factored = sparse.points.selected(panel)
    assert len(panel) == 191 and factored.n_points == 191
    scale = np.abs(d_cov).max()
    np.testing.assert_allclose(factored.blocks(), _blocks(d_cov), rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(factored.dense(), d_cov, rtol=0, atol=1e-9 * scale)
    assert factored.n_stored < 0.5 * d_cov.size  # the stored form is not the dense matrix

    xyz = net.X[panel]
    fu = flatness_uncertainty(xyz, MC, covariance_mm2=factored)
    dim = 3 * factored.n_network + len(factored.camera_factor) + factored.lowrank.shape[1]
    dim += factored.post.shape[1]
    same = flatness_uncertainty(
        xyz, MC, covariance_mm2=_DenseThroughSameNormals(d_cov, factored, dim)
    )
    for f in fu.figures:
        g = same.get(f.scope, f.method)
        assert g.u_mm == pytest.approx(f.u_mm, rel=1e-9), (f.method, g.u_mm, f.u_mm)
    # The previous path (eigen-factor of the dense matrix, other normals): equal in law only.
    eig = flatness_uncertainty(xyz, MC, covariance_mm2=d_cov).get()
    assert eig.u_mc_mm == pytest.approx(fu.get().u_mc_mm, rel=0.2)


def test_sampler_of_the_wrong_size_is_refused(case: Case) -> None:
    from ivmp_core.photogrammetry.sparse_covariance import sparse_network_covariance

    net, used, panel, _ = _setup(case, False)
    factored = sparse_network_covariance(net, used, panel, False).points.selected(panel)
    with pytest.raises(InputError, match="191 points, expected 190"):
        flatness_uncertainty(net.X[panel[:-1]], MC, covariance_mm2=factored)


def test_factored_equals_dense_on_a_self_calibrated_scale_free_network(case: Case) -> None:
    """Self-calibration (every intrinsic of both cameras and the relative pose adjusted, no
    calibration covariance, no bar: scale is a datum direction, as on a real campaign without
    a calibration plate) must give the dense path's point covariance too."""
    from ivmp_core.photogrammetry.network import INTRINSIC_NAMES
    from ivmp_core.photogrammetry.sparse_covariance import sparse_network_covariance

    net = _network(case, free=INTRINSIC_NAMES, sensor=True)
    used = np.arange(len(net.uv))
    weighted_refinement(net, used, 0, 10)
    _, _, panel, _ = _setup(case, False)
    dense = network_covariance(net, used, panel, True)
    sparse = sparse_network_covariance(net, used, panel, True)
    assert sparse.sigma0 == pytest.approx(dense.sigma0, rel=1e-12)
    assert sparse.redundancy == dense.redundancy
    rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
    d_cov = dense.points_mm2[np.ix_(rows, rows)]
    factored = sparse.points.selected(panel)
    scale = np.abs(d_cov).max()
    np.testing.assert_allclose(factored.blocks(), _blocks(d_cov), rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(factored.dense(), d_cov, rtol=0, atol=1e-9 * scale)
    xyz = net.X[panel]
    fu = flatness_uncertainty(xyz, MC, covariance_mm2=factored).get()
    eig = flatness_uncertainty(xyz, MC, covariance_mm2=d_cov).get()
    assert eig.u_mc_mm == pytest.approx(fu.u_mc_mm, rel=0.2)


def test_bars_observed_in_a_self_calibration_equal_the_dense_joint_adjustment(case: Case) -> None:
    """Self-calibration with the bars as distance observations: the factored path (the
    scale-free covariance conditioned on the bars, `condition_on_distances`, then the bars'
    scale) must equal the dense inverse of the normal equations with the bars' rows in them
    (6-parameter inner constraints on the panel), and the bars must leave the similarity-only
    covariance's stretch along x."""
    from ivmp_core.photogrammetry.covariance import datum_basis
    from ivmp_core.photogrammetry.network import INTRINSIC_NAMES, distance_rows, jacobian
    from ivmp_core.photogrammetry.sparse_covariance import (
        add_bar_scale_uncertainty_factored,
        condition_on_distances,
        sparse_network_covariance,
    )

    net = _network(case, free=INTRINSIC_NAMES, sensor=True)
    used = np.arange(len(net.uv))
    _, _, panel, bars = _setup(case, False)
    dist = np.array(bars, dtype=float)
    weighted_refinement(net, used, 0, 10, dist)
    lengths = np.linalg.norm(net.X[dist[:, 1].astype(int)] - net.X[dist[:, 0].astype(int)], axis=1)
    assert np.abs(lengths - dist[:, 2]).max() < 0.005  # the bars' certificates, 5 um
    sparse = sparse_network_covariance(net, used, panel, True)
    conditioned = condition_on_distances(sparse.points, net.X, dist)
    factored = add_bar_scale_uncertainty_factored(conditioned, net.X, panel, bars)
    similarity_only = add_bar_scale_uncertainty_factored(sparse.points, net.X, panel, bars)
    jac, _ = jacobian(net, used)
    jd, _ = distance_rows(net, dist)
    n_mat = (jac.T @ jac).toarray() / sparse.sigma0**2 + (jd.T @ jd).toarray()
    m = len(n_mat)
    rows = net.point_col0 + (3 * panel[:, None] + np.arange(3)).reshape(-1)
    c = np.zeros((m, 6))
    c[rows] = np.linalg.qr(datum_basis(net.X[panel], scale=False))[0]
    bordered = np.block([[n_mat, c], [c.T, np.zeros((6, 6))]])
    d_cov = np.linalg.inv(bordered)[:m, :m][np.ix_(rows, rows)]
    scale = np.abs(d_cov).max()
    np.testing.assert_allclose(factored.blocks(), _blocks(d_cov), rtol=0, atol=1e-8 * scale)
    rms = np.sqrt((factored.sigmas() ** 2).mean(axis=0))
    rms_similarity = np.sqrt((similarity_only.sigmas() ** 2).mean(axis=0))
    assert rms[0] < 0.5 * rms_similarity[0] and rms[2] < 0.5 * rms_similarity[2]
