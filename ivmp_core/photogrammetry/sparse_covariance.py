"""The network's point covariance from the sparse normal equations (`factored_covariance` form).

Same quantity as `covariance.network_covariance` (inner constraints on the datum points,
sigma0^2, calibration consider term; its docstring), computed without a dense 3N x 3N:

1. The datum defect is removed by holding d (6 or 7) camera parameters, chosen by a pivoted QR
   of the camera part of the null space so that the held set is admissible. That gives a
   generalized inverse Q_any of N; the inner-constraint one is its S-transform
   ``Q = S Q_any S^T``, ``S = I - H (C^T H)^-1 C^T`` (H the null space, C the constraints).
   C is zero off the points, so on the points S is ``I - G C_p^T``, ``G = H_p (C_p^T H_p)^-1``,
   with H_p the similarity motions of all points: an identity-plus-rank-d transform.
2. With the points eliminated (V: 3 x 3 point blocks, W: camera-point coupling, U: camera
   block), the reduced camera system ``S_c = U - W V^-1 W^T`` (m ~ 6 per station, dense and
   small) gets a dense Cholesky (LAPACK via scipy): at 88 stations m ~ 550, a few ms, so a
   sparse Cholesky (CHOLMOD) would buy nothing here and cost a system library in CI. Then
   ``Q_any`` on the points is ``V^-1 + F S_c^-1 F^T``, ``F = V^-1 W^T`` (sparse).
3. The consider term: ``N_xc`` is orthogonal to the null space (it lies in the range of
   ``J^T``), so ``Q N_xc = S Q_any N_xc``: one Schur solve with r <= 24 right-hand sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve, cholesky, qr

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.covariance import bar_scale_gradient, consider_normals, datum_basis
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from ivmp_core.photogrammetry.network import Network, jacobian


@dataclass(frozen=True)
class SparseNetworkCovariance:
    """``points``: covariance of every network point (output order = network order), datum,
    scaling and fields as `covariance.NetworkCovariance`."""

    points: FactoredCovariance
    sigma0: float
    redundancy: int
    datum_defect: int
    calibration_share: float = 0.0


def _point_blocks(jp: sp.csr_matrix, p: int) -> np.ndarray:
    """(P, 3, 3) diagonal blocks of ``Jp^T Jp`` (each row of Jp touches one point)."""
    n_pp = (jp.T @ jp).tocoo()
    blocks = np.zeros((p, 3, 3))
    same = n_pp.row // 3 == n_pp.col // 3
    np.add.at(
        blocks, (n_pp.row[same] // 3, n_pp.row[same] % 3, n_pp.col[same] % 3), n_pp.data[same]
    )
    return blocks


def _block_diagonal(blocks: np.ndarray) -> sp.csr_matrix:
    p = len(blocks)
    r = np.repeat(np.arange(3 * p), 3)
    c = (3 * np.arange(p)[:, None, None] + np.zeros((1, 3, 1), int) + np.arange(3)).reshape(-1)
    return sp.csr_matrix((blocks.reshape(-1), (r, c)), shape=(3 * p, 3 * p))


def _held_columns(jc: sp.csr_matrix, jp: sp.csr_matrix, h_p: np.ndarray) -> np.ndarray:
    """d camera columns whose fixing is an admissible minimal datum (pivoted QR of H_c)."""
    u = (jc.T @ jc).toarray()
    d = 1.0 / np.sqrt(np.diag(u))
    try:
        fac = cho_factor(u * d[:, None] * d[None, :])
    except LinAlgError as exc:
        raise InputError(
            "the network is not determined beyond its datum: a frame with too few points"
        ) from exc
    # Camera part of the null space, in Jacobi-scaled units: J_c h_c = -J_p h_p.
    h_c = -cho_solve(fac, d[:, None] * (jc.T @ (jp @ h_p)))
    _, _, piv = qr(h_c.T, mode="economic", pivoting=True)
    return np.sort(piv[: h_p.shape[1]])


def sparse_network_covariance(
    net: Network,
    used: np.ndarray,
    datum_points: np.ndarray,
    scale_free: bool,
    calibration_cov: np.ndarray | None = None,
) -> SparseNetworkCovariance:
    """Factored covariance of all points of ``net``; arguments as `covariance.network_covariance`."""
    jac, res = jacobian(net, used)
    m_all = jac.shape[1]
    defect = 7 if scale_free else 6
    redundancy = len(res) - m_all + defect
    if redundancy <= 0:
        raise InputError(
            f"{len(res) // 2} observations cannot determine {m_all} unknowns (no redundancy)"
        )
    sigma0 = float(np.sqrt(res @ res / redundancy))
    col_sq = np.asarray(jac.multiply(jac).sum(axis=0)).ravel()
    if (col_sq <= 0).any():
        raise InputError(f"{int((col_sq <= 0).sum())} unknowns are not observed at all")
    p, mc0 = len(net.X), net.point_col0
    jac = jac.tocsc()
    jp = jac[:, mc0:].tocsr()
    h_p = np.linalg.qr(datum_basis(net.X, scale_free))[0]
    held = _held_columns(jac[:, :mc0].tocsr(), jp, h_p)
    keep = np.setdiff1d(np.arange(mc0), held)
    jc = jac[:, keep].tocsr()

    v = _point_blocks(jp, p)
    try:
        v_inv = np.linalg.inv(v)
        r_fac = np.linalg.cholesky(v_inv)
    except np.linalg.LinAlgError as exc:
        raise InputError(
            "the network is not determined beyond its datum: a point with too few observations"
        ) from exc
    w_t = (jp.T @ jc).tocsr()  # (3P, m) = W^T
    f = (_block_diagonal(v_inv) @ w_t).tocsr()  # V^-1 W^T
    s_c = (jc.T @ jc).toarray() - (w_t.T @ f).toarray()
    d = 1.0 / np.sqrt(np.clip(np.diag(s_c), 1e-300, None))
    try:
        l_scaled = cholesky(0.5 * (s_c + s_c.T) * d[:, None] * d[None, :], lower=True)
    except LinAlgError as exc:
        raise InputError(
            "the network is not determined beyond its datum: disconnected images, "
            "or a point or frame with too few observations"
        ) from exc
    l_c = l_scaled / d[:, None]  # S_c = L L^T
    if not np.isfinite(l_c).all() or np.diag(l_scaled).min() < 1e-7:
        raise InputError(
            "the network is not determined beyond its datum: disconnected images, "
            "or a point or frame with too few observations"
        )

    c_p = np.zeros((3 * p, defect))
    rows = (3 * np.asarray(datum_points)[:, None] + np.arange(3)).reshape(-1)
    c_p[rows] = np.linalg.qr(datum_basis(net.X[datum_points], scale_free))[0]
    g = h_p @ np.linalg.inv(c_p.T @ h_p)

    lowrank = np.zeros((3 * p, 0))
    if calibration_cov is not None:
        parts = consider_normals(net, used, calibration_cov)
        if parts is not None:
            n_xc, c_mat = parts
            b_c, b_p = n_xc[keep], n_xc[mc0:]
            x_c = cho_solve((l_c, True), b_c - f.T @ b_p)
            q_p = np.einsum("pij,pjk->pik", v_inv, b_p.reshape(p, 3, -1)).reshape(3 * p, -1)
            q_p -= f @ x_c  # (Q_any N_xc) on the points
            lam, vec = np.linalg.eigh(0.5 * (c_mat + c_mat.T))
            lowrank = -q_p @ (vec * np.sqrt(np.clip(lam, 0.0, None)))

    base = FactoredCovariance(
        point_factor=sigma0 * r_fac,
        coupling=(-sigma0 * f).tocsr(),
        camera_factor=l_c,
        lowrank=np.zeros((3 * p, 0)),
        transform_a=np.zeros((3 * p, 0)),
        transform_b=np.zeros((3 * p, 0)),
        post=np.zeros((3 * p, 0)),
        rows=np.arange(p, dtype=np.int64),
    ).transformed(-g, c_p)
    share = 0.0
    if lowrank.shape[1]:
        withcal = FactoredCovariance(**{**base.__dict__, "lowrank": lowrank})
        total = float(np.trace(withcal.blocks(), axis1=1, axis2=2).sum())
        alone = float(np.trace(base.blocks(), axis1=1, axis2=2).sum())
        share = (total - alone) / max(total, 1e-300)
        base = withcal
    return SparseNetworkCovariance(base, sigma0, int(redundancy), defect, share)


def add_bar_scale_uncertainty_factored(
    cov: FactoredCovariance,
    X: np.ndarray,
    panel: np.ndarray,
    bar_ends: list[tuple[int, int, float, float]],
) -> FactoredCovariance:
    """`covariance.add_bar_scale_uncertainty` on the factored form; output points = ``panel``.

    ``cov``: all P points (output order = network order), 7-parameter datum, scaled.
    """
    p = len(X)
    grad, cert_var = bar_scale_gradient(X, bar_ends)
    rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
    centred = np.zeros(3 * p)
    centred[rows] = (X[panel] - X[panel].mean(axis=0)).reshape(-1)
    g6 = np.zeros((3 * p, 6))
    g6[rows] = np.linalg.qr(datum_basis(X[panel], scale=False))[0]
    out = cov.transformed(centred[:, None], grad[:, None])
    out = out.with_post(np.sqrt(cert_var) * centred[:, None])
    out = out.transformed(-g6, g6)
    return out.selected(panel)


def condition_on_distances(
    cov: FactoredCovariance, X: np.ndarray, distances: np.ndarray
) -> FactoredCovariance:
    """The covariance of all P points when known distances (`scale_bars.bar_distances`) are
    observations of the adjustment too, the scale excepted (`add_bar_scale_uncertainty_factored`
    adds the bars' scale after this).

    ``cov``: all P points (output order = network order) in the 7-parameter datum, scaled.
    The linear update of a Gaussian on the distance observations ``l = J x + g s + n``,
    n ~ N(0, R), with the scale s a free nuisance (g: the lengths, what a relative scale
    moves them by): ``S = J Q J^T + R``, ``P = S^-1 - S^-1 g (g^T S^-1 g)^-1 g^T S^-1``,
    ``K = Q J^T P``; then ``Q' = (I - K J) Q (I - K J)^T + K R K^T`` (= ``Q - Q J^T P J Q``),
    kept factored: a rank-k transform and a rank-k post term. With one distance it changes
    nothing (the scale takes it all)."""
    a, b = distances[:, 0].astype(int), distances[:, 1].astype(int)
    k, p = len(distances), len(X)
    d = X[b] - X[a]
    m = np.linalg.norm(d, axis=1)
    jt = np.zeros((3 * p, k))  # J^T: d length / d coordinates
    for i in range(k):
        jt[3 * b[i] : 3 * b[i] + 3, i] += d[i] / m[i]
        jt[3 * a[i] : 3 * a[i] + 3, i] -= d[i] / m[i]
    q_jt = cov.times(jt)
    r = np.diag(distances[:, 3] ** 2)
    s_inv = np.linalg.inv(jt.T @ q_jt + r)
    sg = s_inv @ m
    proj = s_inv - np.outer(sg, sg) / float(m @ sg)
    gain = q_jt @ proj
    return cov.transformed(-gain, jt).with_post(gain @ np.sqrt(r))
