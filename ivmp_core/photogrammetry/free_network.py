"""Free-network bundle adjustment with the photogrammetric camera model (one camera, no rig).

Gauss-Markov model, own Gauss-Newton: pycolmap's cost functions cannot express AICON's
corrections (radial about r0, decentering, affinity/shear on the projected reduced coordinates),
and reproducing AICON needs its exact weighting and datum. Unknowns: the free interior
parameters, six per image (X0, Y0, Z0 mm, omega, phi, kappa rad), three per object point.
Observations: image coordinates (mm, weight sigma0^2 / sigma_image^2 = 1) and distances (scale
bars, weight sigma0^2 / sigma_d^2). Datum: inner constraints over all object points (translation
and rotation; also scale when no distance is given), as bordered normal equations.

Solution: the normal equations are sparse; the object points are eliminated (their block is
block-diagonal with 3 x 3 blocks, coupled only by distances: scipy's sparse LU solves it in
linear time), leaving the reduced camera system with the datum multipliers, which is dense
(6 per image + interior + 6) and solved with LAPACK's symmetric indefinite solver. The same
factors give the covariance: per-point 3 x 3 blocks always, the full matrix when it is small.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.params import Params
from ivmp_core.photogrammetry.photogrammetric_camera import PhotogrammetricCamera, project


class FreeNetworkParams(Params):
    """Weights, convergence and the outlier test of the free-network adjustment."""

    sigma_image_mm: float = Field(default=0.0005, gt=0.0)  # AICON's a-priori s0 in its protocol
    max_iterations: int = Field(default=30, ge=1, le=200)
    converged_mm: float = Field(default=1e-7, gt=0.0)  # largest point / centre update
    outlier_test_value: float = Field(default=4.706, gt=0.0)  # AICON's, from its protocol
    max_outliers: int = Field(default=20, ge=0)
    full_covariance_max_unknowns: int = Field(default=6000, ge=0)


@dataclass(frozen=True)
class NetworkData:
    """Indexed observations. ``image_index``/``point_index``: (n,) int into ``image_ids``
    (m,) and ``point_ids`` (p,); ``xy_mm``: (n, 2) measured image coordinates;
    ``distance_points``: (d, 2) int point indices; ``distance_mm``, ``distance_sigma_mm``: (d,)."""

    image_ids: np.ndarray
    point_ids: np.ndarray
    image_index: np.ndarray
    point_index: np.ndarray
    xy_mm: np.ndarray
    distance_points: np.ndarray
    distance_mm: np.ndarray
    distance_sigma_mm: np.ndarray
    sigma_xy_mm: np.ndarray | None = None  # (n,) per image point; None: params.sigma_image_mm


@dataclass(frozen=True)
class FreeNetworkResult:
    """Adjusted network. Poses (m, 6) X0, Y0, Z0 mm, omega, phi, kappa rad; points (p, 3) mm;
    ``residual_mm`` (n, 2) computed - measured; ``used`` (n,) False for rejected outliers;
    ``point_cov_mm2`` (p, 3, 3) and ``pose_sigma`` (m, 6) scaled by the a-posteriori s0;
    ``interior_cov`` (k, k) of the camera's free parameters (``camera.free`` order);
    ``point_cov_full_mm2`` (3p, 3p) or None when too large; ``test_value`` (n, 2) standardised
    residuals |v| sqrt(p) / (s0 sqrt(r)) with ``redundancy_number`` r (n, 2): exact when the full
    covariance is computed, else the mean r / n; ``distance_adjusted_mm`` (d,)."""

    camera: PhotogrammetricCamera
    poses: np.ndarray
    points: np.ndarray
    residual_mm: np.ndarray
    used: np.ndarray
    sigma0_mm: float
    redundancy: int
    n_iterations: int
    point_cov_mm2: np.ndarray
    pose_sigma: np.ndarray
    interior_cov: np.ndarray
    point_cov_full_mm2: np.ndarray | None
    test_value: np.ndarray
    redundancy_number: np.ndarray
    distance_adjusted_mm: np.ndarray
    outliers: tuple[tuple[int, int], ...]


def inner_constraints(points: np.ndarray, with_scale: bool) -> np.ndarray:
    """(p, 3) points -> (3p, 6 or 7) inner-constraint matrix (translation, rotation[, scale])."""
    rel = points - points.mean(axis=0)
    rel = rel / np.sqrt((rel**2).sum(axis=1).mean())  # conditioning only
    p = len(points)
    g = np.zeros((p, 3, 7))
    g[:, 0, 0] = g[:, 1, 1] = g[:, 2, 2] = 1.0
    x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
    g[:, 1, 3], g[:, 2, 3] = -z, y
    g[:, 0, 4], g[:, 2, 4] = z, -x
    g[:, 0, 5], g[:, 1, 5] = -y, x
    g[:, :, 6] = rel
    return g.reshape(3 * p, 7)[:, : 7 if with_scale else 6]


def _design(data, camera, poses, points, used, params):
    """Rows of the weighted design matrix: column indices (rows, 16), values, misclosure."""
    free = camera.free_indices()
    k, m = len(free), len(data.image_ids)
    obs_i = np.flatnonzero(used)
    img, pt = data.image_index[obs_i], data.point_index[obs_i]
    pr = project(camera, poses[img], points[pt])
    if (pr.depth <= 0).any():
        bad = obs_i[np.flatnonzero(pr.depth <= 0)[0]]
        raise InputError(
            f"point {data.point_ids[data.point_index[bad]]} lies behind image "
            f"{data.image_ids[data.image_index[bad]]}: orientation failed"
        )
    n = len(obs_i)
    cols = np.empty((n, 2, k + 9), dtype=np.int64)
    vals = np.empty((n, 2, k + 9))
    cols[:, :, :k] = np.arange(k)
    cols[:, :, k : k + 6] = (k + 6 * img)[:, None, None] + np.arange(6)
    cols[:, :, k + 6 :] = (k + 6 * m + 3 * pt)[:, None, None] + np.arange(3)
    vals[:, :, :k] = pr.d_interior[:, :, free]
    vals[:, :, k : k + 6] = pr.d_pose
    vals[:, :, k + 6 :] = pr.d_point
    misclosure = (data.xy_mm[obs_i] - pr.xy_mm).reshape(-1)
    sigma = params.sigma_image_mm if data.sigma_xy_mm is None else data.sigma_xy_mm[obs_i]
    weight = np.repeat(np.broadcast_to((params.sigma_image_mm / sigma) ** 2, (n,)), 2)
    # distances
    a, b = data.distance_points[:, 0], data.distance_points[:, 1]
    diff = points[b] - points[a]
    length = np.linalg.norm(diff, axis=1)
    unit = diff / length[:, None]
    dcols = np.concatenate(
        [(k + 6 * m + 3 * a)[:, None] + np.arange(3), (k + 6 * m + 3 * b)[:, None] + np.arange(3)],
        1,
    )
    dvals = np.concatenate([-unit, unit], axis=1)
    dw = (params.sigma_image_mm / data.distance_sigma_mm) ** 2
    return (
        cols.reshape(2 * n, -1),
        vals.reshape(2 * n, -1),
        misclosure,
        weight,
        dcols,
        dvals,
        data.distance_mm - length,
        dw,
        pr,
        length,
    )


def _normal(cols, vals, w, weight, dcols, dvals, dw_obs, dw, n_unknowns):
    rows = np.repeat(np.arange(len(cols)), cols.shape[1])
    a = scipy.sparse.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(len(cols), n_unknowns))
    drows = np.repeat(np.arange(len(dcols)), 6)
    ad = scipy.sparse.csr_matrix(
        (dvals.ravel(), (drows, dcols.ravel())), shape=(len(dcols), n_unknowns)
    )
    pa = a.multiply(weight[:, None]).tocsr()
    pad = ad.multiply(dw[:, None]).tocsr()
    normal = (a.T @ pa + ad.T @ pad).tocsr()
    rhs = pa.T @ w + pad.T @ dw_obs
    return normal, rhs


def _block_inverse(npp: scipy.sparse.csr_matrix, coupled: np.ndarray) -> scipy.sparse.csr_matrix:
    """Inverse of the (3p, 3p) point block: 3 x 3 blocks, plus dense groups of points that
    distances couple (``coupled``: (p,) group label, -1 for a point no distance touches)."""
    p = npp.shape[0] // 3
    idx = np.arange(3 * p).reshape(p, 3)
    blocks = np.empty((p, 3, 3))
    for i in range(3):
        for j in range(3):
            blocks[:, i, j] = np.asarray(npp[idx[:, i], idx[:, j]]).ravel()
    inv = np.linalg.inv(blocks)
    rows = np.repeat(idx, 3, axis=1).ravel()
    cols = np.tile(idx, (1, 3)).ravel()
    keep = np.repeat(coupled < 0, 9)
    r_list, c_list, v_list = [rows[keep]], [cols[keep]], [inv.ravel()[keep]]
    for label in np.unique(coupled[coupled >= 0]):
        members = idx[coupled == label].ravel()
        sub = np.linalg.inv(npp[members][:, members].toarray())
        r_list.append(np.repeat(members, len(members)))
        c_list.append(np.tile(members, len(members)))
        v_list.append(sub.ravel())
    return scipy.sparse.csr_matrix(
        (np.concatenate(v_list), (np.concatenate(r_list), np.concatenate(c_list))), shape=npp.shape
    )


def coupled_groups(n_points: int, distance_points: np.ndarray) -> np.ndarray:
    """(p,) group label of points joined by distances (-1: not in any distance)."""
    label = np.full(n_points, -1)
    if len(distance_points) == 0:
        return label
    graph = scipy.sparse.coo_matrix(
        (np.ones(len(distance_points)), (distance_points[:, 0], distance_points[:, 1])),
        shape=(n_points, n_points),
    )
    _, comp = scipy.sparse.csgraph.connected_components(graph, directed=False)
    touched = np.unique(distance_points)
    label[touched] = comp[touched]
    return label


class _Solver:
    """Factors of the bordered normal equations with the object points eliminated."""

    def __init__(self, normal, g, n_cam, coupled):
        # Jacobi scaling: mm, rad and A2 (mm^-4) columns differ by 1e12 in the raw normals
        self.nc = n_cam
        diag = normal.diagonal()
        self.scale = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
        dmat = scipy.sparse.diags(self.scale)
        normal = (dmat @ normal @ dmat).tocsr()
        g = g * self.scale[n_cam:, None]
        g = g / np.linalg.norm(g, axis=0)
        self.w = _block_inverse(normal[n_cam:, n_cam:].tocsr(), coupled)
        b_mat = np.hstack([normal[n_cam:, :n_cam].toarray(), g])
        self.wb = self.w @ b_mat
        d = np.zeros((b_mat.shape[1], b_mat.shape[1]))
        d[:n_cam, :n_cam] = normal[:n_cam, :n_cam].toarray()
        self.s = d - b_mat.T @ self.wb
        self.s_lu = scipy.linalg.lu_factor(self.s)  # symmetric indefinite (datum multipliers)
        self.b_mat = b_mat

    def solve(self, rhs):
        rhs = rhs * self.scale
        rp = rhs[self.nc :]
        wbp = self.w @ rp
        rz = (
            np.concatenate([rhs[: self.nc], np.zeros(self.s.shape[0] - self.nc)])
            - self.b_mat.T @ wbp
        )
        z = scipy.linalg.lu_solve(self.s_lu, rz)
        dp = wbp - self.wb @ z
        return np.concatenate([z[: self.nc], dp]) * self.scale

    def covariance(self, full: bool):
        """(Q_cc, per-point (p, 3, 3) Q_pp blocks, full Q or None) in the inner-constraint datum."""
        s_inv = scipy.linalg.lu_solve(self.s_lu, np.eye(len(self.s)))
        s_inv = 0.5 * (s_inv + s_inv.T)
        n_p = self.wb.shape[0] // 3
        wb3 = self.wb.reshape(n_p, 3, -1)
        blocks = np.einsum("pia,pja->pij", (self.wb @ s_inv).reshape(wb3.shape), wb3)
        w_diag = self.w.tocsr()
        for i in range(3):
            for j in range(3):
                blocks[:, i, j] += np.asarray(
                    w_diag[np.arange(i, 3 * n_p, 3), np.arange(j, 3 * n_p, 3)]
                ).ravel()
        sc, sp = self.scale[: self.nc], self.scale[self.nc :].reshape(n_p, 3)
        blocks *= sp[:, :, None] * sp[:, None, :]
        q_cc = s_inv[: self.nc, : self.nc] * sc[:, None] * sc[None, :]
        q_full = None
        if full:
            q_pp = self.w.toarray() + self.wb @ s_inv @ self.wb.T
            q_pc = -(self.wb @ s_inv[:, : self.nc])
            q_full = np.block(
                [[s_inv[: self.nc, : self.nc], q_pc.T], [q_pc, 0.5 * (q_pp + q_pp.T)]]
            )
            q_full *= self.scale[:, None] * self.scale[None, :]
        return q_cc, blocks, q_full


def _redundancy_numbers(cols, vals, weight, q_full):
    """Per-row r_i = 1 - p_i a_i Q a_i^T (rows of image observations)."""
    q_sub = q_full[cols[:, :, None], cols[:, None, :]]
    aqa = np.einsum("ri,rij,rj->r", vals, q_sub, vals)
    return 1.0 - weight * aqa


def adjust_free_network(
    data: NetworkData,
    camera: PhotogrammetricCamera,
    poses: np.ndarray,
    points: np.ndarray,
    params: FreeNetworkParams | None = None,
    progress=None,
) -> FreeNetworkResult:
    """Adjust the network from approximate ``poses`` (m, 6) and ``points`` (p, 3).

    Iterates Gauss-Newton to convergence, then tests the standardised residuals
    (|v| / (s0 sqrt(r)), AICON's test) and rejects the worst image point above
    ``outlier_test_value``, one at a time, re-adjusting after each. ``progress``: optional
    callable(str) for stderr messages.
    """
    params = params or FreeNetworkParams()
    used = np.ones(len(data.image_index), dtype=bool)
    outliers: list[tuple[int, int]] = []
    while True:
        result = _adjust_once(data, camera, poses, points, used, params, progress)
        camera, poses, points = result.camera, result.poses, result.points
        if len(outliers) >= params.max_outliers:
            break
        t = np.where(used[:, None], result.test_value, 0.0).max(axis=1)
        worst = int(np.argmax(t))
        if t[worst] <= params.outlier_test_value:
            break
        used[worst] = False
        outliers.append(
            (
                int(data.image_ids[data.image_index[worst]]),
                int(data.point_ids[data.point_index[worst]]),
            )
        )
        if progress:
            progress(
                f"outlier: point {outliers[-1][1]} in image {outliers[-1][0]} (test {t[worst]:.2f})"
            )
    return FreeNetworkResult(**{**result.__dict__, "outliers": tuple(outliers)})


def _adjust_once(data, camera, poses, points, used, params, progress):
    poses, points = poses.copy(), points.copy()
    free = camera.free_indices()
    k, m, p = len(free), len(poses), len(points)
    n_cam, n_unknowns = k + 6 * m, k + 6 * m + 3 * p
    with_scale = len(data.distance_mm) == 0
    coupled = coupled_groups(p, data.distance_points)
    for iteration in range(1, params.max_iterations + 1):
        cols, vals, w, weight, dcols, dvals, dw_obs, dw, _, _ = _design(
            data, camera, poses, points, used, params
        )
        normal, rhs = _normal(cols, vals, w, weight, dcols, dvals, dw_obs, dw, n_unknowns)
        g = inner_constraints(points, with_scale)
        solver = _Solver(normal, g, n_cam, coupled)
        dx = solver.solve(rhs)
        values = camera.values.copy()
        values[free] += dx[:k]
        camera = camera.with_values(values)
        poses += dx[k:n_cam].reshape(m, 6)
        points += dx[n_cam:].reshape(p, 3)
        step = max(np.abs(dx[n_cam:]).max(), np.abs(dx[k:n_cam].reshape(m, 6)[:, :3]).max())
        if progress:
            progress(f"adjust: iteration {iteration}, largest update {step:.2e} mm")
        if step < params.converged_mm:
            break
    else:
        raise InputError(
            f"adjustment did not converge in {params.max_iterations} iterations "
            f"(last update {step:.2e} mm): check the initial values and the observations"
        )
    cols, vals, w, weight, dcols, dvals, dw_obs, dw, _, length = _design(
        data, camera, poses, points, used, params
    )
    # covariance from the last iteration's factors: its update was below converged_mm
    n_obs = len(w) + len(dw_obs)
    redundancy = n_obs - n_unknowns + (7 if with_scale else 6)
    if redundancy <= 0:
        raise InputError(f"network has no redundancy ({n_obs} observations, {n_unknowns} unknowns)")
    vtpv = float(weight @ w**2 + dw @ dw_obs**2)
    s0 = params.sigma_image_mm * np.sqrt(vtpv / redundancy / params.sigma_image_mm**2)
    full = n_unknowns <= params.full_covariance_max_unknowns
    q_cc, q_blocks, q_full = solver.covariance(full)
    residual = np.zeros_like(data.xy_mm)
    residual[used] = -w.reshape(-1, 2)
    r_num = np.ones_like(data.xy_mm)
    if q_full is not None:
        r_num[used] = _redundancy_numbers(cols, vals, weight, q_full).reshape(-1, 2)
    else:
        # no full cofactor matrix: every observation gets the mean redundancy number r / n
        r_num[used] = redundancy / n_obs
    test = np.zeros_like(data.xy_mm)
    test[used] = (
        np.abs(w.reshape(-1, 2))
        * np.sqrt(weight.reshape(-1, 2))
        / (s0 * np.sqrt(np.maximum(r_num[used], 1e-12)))
    )
    var = s0**2
    pose_var = np.diag(q_cc)[k:].reshape(m, 6) * var
    return FreeNetworkResult(
        camera=camera,
        poses=poses,
        points=points,
        residual_mm=residual,
        used=used.copy(),
        sigma0_mm=float(s0),
        redundancy=int(redundancy),
        n_iterations=iteration,
        point_cov_mm2=q_blocks * var,
        pose_sigma=np.sqrt(np.maximum(pose_var, 0.0)),
        interior_cov=q_cc[:k, :k] * var,
        point_cov_full_mm2=None if q_full is None else q_full[n_cam:, n_cam:] * var,
        test_value=test,
        redundancy_number=r_num,
        distance_adjusted_mm=length,
        outliers=(),
    )
