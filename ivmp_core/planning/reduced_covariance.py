"""The planned network's point covariance with the station poses eliminated first (fast).

The same quantity as `photogrammetry.covariance.network_covariance` (inner constraints on the
datum points, sigma0^2 a posteriori, the calibration as consider parameters; its docstring),
by block elimination instead of one dense inverse of the whole bordered normal matrix. A
designed plan has many more pose unknowns than points (230 stations: 1380 pose unknowns
against 585 point coordinates), and each observation touches one station, so the pose part
``U`` of the normal matrix is block diagonal (6 x 6 per station). Eliminating it,

    K = [ V - W^T U^-1 W   C ]      (V: the rest, points and any free calibration unknowns;
        [ C^T              0 ]       W: pose-rest coupling; C: the inner constraints),

is the Schur complement of ``U`` in the bordered matrix, so ``K^-1``'s leading block is the
inner-constrained covariance of the rest exactly, and the pose rows of the full inverse are
``-Q W^T U^-1``: the consider term's sensitivity ``S = -N_xx^- N_xc`` on the points is
``-Q (N_rc - W^T U^-1 N_fc)``. The dense work is on the rest alone (585 + 7 unknowns at 230
stations against 1971), and the results equal `network_covariance`'s to float round-off
(`tests/ivmp_core/planning/test_reduced_covariance.py`). Jacobi scaling and the rank check are
`network_covariance`'s.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.covariance import (
    NetworkCovariance,
    consider_normals,
    datum_basis,
    sigma0_of,
)
from ivmp_core.photogrammetry.network import Network, jacobian

_UNDETERMINED = (
    "the network is not determined beyond its datum: disconnected images, "
    "or a point or frame with too few observations"
)


def _pose_blocks(jac_f: sp.csr_matrix, n_frames: int) -> np.ndarray:
    """(F, 6, 6) diagonal blocks of ``J_f^T J_f`` (each row of J_f touches one frame)."""
    coo = jac_f.tocoo()
    frame = coo.col // 6
    dense = np.zeros((jac_f.shape[0], 6))
    dense[coo.row, coo.col % 6] = coo.data
    row_frame = np.zeros(jac_f.shape[0], dtype=np.int64)
    row_frame[coo.row] = frame
    blocks = np.zeros((n_frames, 6, 6))
    np.add.at(blocks, row_frame, dense[:, :, None] * dense[:, None, :])
    return blocks


def reduced_network_covariance(
    net: Network,
    used: np.ndarray,
    datum_points: np.ndarray,
    scale_free: bool,
    calibration_cov: np.ndarray | None = None,
) -> NetworkCovariance:
    """`network_covariance`'s result (same arguments, same fields) by pose elimination."""
    jac, res = jacobian(net, used)
    m = jac.shape[1]
    sigma0, redundancy = sigma0_of(res, m, scale_free)
    defect = 7 if scale_free else 6
    n_f = len(net.R)
    mf = 6 * n_f
    jac = jac.tocsc()
    jac_f, jac_r = jac[:, :mf].tocsr(), jac[:, mf:].tocsr()
    u = _pose_blocks(jac_f, n_f)
    n_rr = (jac_r.T @ jac_r).toarray()
    diag = np.concatenate([np.diagonal(u, axis1=1, axis2=2).reshape(-1), np.diag(n_rr)])
    if (diag <= 0).any():
        raise InputError(f"{int((diag <= 0).sum())} unknowns are not observed at all")
    d = 1.0 / np.sqrt(diag)  # Jacobi scaling, as network_covariance's
    d_f, d_r = d[:mf].reshape(n_f, 6), d[mf:]
    u_s = u * d_f[:, :, None] * d_f[:, None, :]
    w = (jac_f.T @ jac_r).toarray().reshape(n_f, 6, -1) * d_f[:, :, None] * d_r[None, None, :]
    if np.linalg.cond(u_s).max() > 1e12:
        raise InputError(_UNDETERMINED)
    u_inv_w = np.linalg.solve(u_s, w)  # (F, 6, r)
    schur = n_rr * d_r[:, None] * d_r[None, :] - np.einsum("fir,fis->rs", w, u_inv_w)
    r = len(d_r)
    p0 = net.point_col0 - mf  # the points' first column among the rest
    c = np.zeros((r, defect))
    rows = p0 + (3 * np.asarray(datum_points)[:, None] + np.arange(3)).reshape(-1)
    c[rows] = np.linalg.qr(datum_basis(net.X[datum_points], scale_free))[0]
    cs = c * d_r[:, None]
    cs /= np.linalg.norm(cs, axis=0)
    bordered = np.block([[0.5 * (schur + schur.T), cs], [cs.T, np.zeros((defect,) * 2)]])
    try:
        inverse = np.linalg.inv(bordered)
    except np.linalg.LinAlgError:
        inverse = np.full_like(bordered, np.nan)
    check = np.abs(bordered @ inverse - np.eye(len(bordered))).max()
    if not np.isfinite(check) or check > 1e-6:
        raise InputError(_UNDETERMINED)
    q_rr = inverse[:r, :r]  # scaled units
    pc = slice(p0, r)
    q_pts = q_rr[pc, pc] * d_r[pc, None] * d_r[None, pc] * sigma0**2
    share = 0.0
    if calibration_cov is not None:
        parts = consider_normals(net, used, calibration_cov)
        if parts is not None:
            n_xc, c_mat = parts
            b = n_xc[mf:] * d_r[:, None] - np.einsum(
                "fir,fi...->r...", u_inv_w, n_xc[:mf].reshape(n_f, 6, -1) * d_f[:, :, None]
            )
            sens = -(q_rr[pc] @ b) * d_r[pc, None]  # (3P, n_consider)
            extra = sens @ c_mat @ sens.T
            share = float(np.trace(extra) / max(np.trace(extra) + np.trace(q_pts), 1e-300))
            q_pts = q_pts + extra
    q_pts = 0.5 * (q_pts + q_pts.T)
    return NetworkCovariance(q_pts, sigma0, int(redundancy), defect, share)
