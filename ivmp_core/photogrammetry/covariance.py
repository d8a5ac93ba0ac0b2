"""Full marginal point covariance of the adjusted network in a free-network datum.

pycolmap's ``estimate_ba_covariance`` gives point covariances conditional on the poses (held
fixed), which underestimates the errors by 10-25 % on our networks, and it is not scaled by the
a-posteriori variance factor. Here the weighted normal matrix ``N = J^T J`` of every unknown
(frame poses, the assistant's pose if refined, free intrinsics, all points; `network.jacobian`)
is inverted under inner constraints on the datum points' coordinates:

    [ N   C ] [Q  .]
    [ C^T 0 ] [.  .]  = inverse,   C = the similarity motions of the datum points (zero on
                                   every other unknown),

so ``Q`` is the minimum-trace (over the datum points) generalized inverse: the covariance of
the points after a least-squares rigid alignment of the datum points to the truth, which is how
the accuracy bench measures errors. ``C`` has 6 columns (translation, rotation) with a calibrated
rig, whose baseline fixes scale; 7 (plus scale) when the rig's relative pose is refined, where
scale comes from the bars and `add_bar_scale_uncertainty` adds its variance. Everything is
multiplied by ``sigma0^2`` (a-posteriori).

The calibrated intrinsics and rig offset are held in the adjustment, but they are estimates
with their own covariance ``C`` (the calibration's, `rig_quality.COVARIANCE_PARAMETERS`). Given
it, their effect is added as *consider* parameters: the estimate's sensitivity to them is
``S = -N_xx^- N_xc`` (same inner-constrained inverse, so the same datum) and the points'
covariance becomes ``sigma0^2 N_xx^- + S C S^T``. Without it they are treated as exact.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.network import INTRINSIC_NAMES, Network, jacobian


@dataclass(frozen=True)
class NetworkCovariance:
    """``points_mm2`` (3P, 3P) float64 covariance of every point of the network (x, y, z per
    point, network order), datum as in the module docstring, scaled by ``sigma0**2``;
    ``sigma0`` a posteriori (unitless, 1 = the stated sigma_px); ``redundancy`` = residuals minus
    unknowns plus datum defect; ``datum_defect`` 6 or 7; ``calibration_share``: fraction of
    the points' total variance that comes from the calibration (0 without its covariance)."""

    points_mm2: np.ndarray
    sigma0: float
    redundancy: int
    datum_defect: int
    calibration_share: float = 0.0


def network_calibration_covariance(
    calibration_cov: np.ndarray, assistant_from_main: np.ndarray
) -> np.ndarray:
    """The calibration's (24, 24) covariance in the network's parameters.

    Intrinsics are the same numbers in both (OpenCV's pixel convention is ours); the rig
    offset goes from OpenCV's (rotation vector r, t) to the network's left perturbation
    (dtheta, dt) of ``assistant_from_main``: ``dtheta = A dr`` with A the left Jacobian of
    the rotation at r, ``dt = d t_cv + [t]x dtheta``.
    """
    cov = np.asarray(calibration_cov, dtype=np.float64)
    if cov.shape != (24, 24) or not np.all(np.isfinite(cov)):
        raise InputError(
            f"the calibration covariance must be a finite 24 x 24 matrix, got {cov.shape}"
        )
    rot = np.asarray(assistant_from_main, dtype=np.float64)[:3, :3]
    t = np.asarray(assistant_from_main, dtype=np.float64)[:3, 3]
    # Not cv2.Rodrigues on a near-identity difference: it returns 0 below 1e-5 rad.
    phi = Rotation.from_matrix(rot).as_rotvec()
    theta = float(np.linalg.norm(phi))
    wx = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if theta < 1e-8:
        a = np.eye(3) + 0.5 * wx
    else:  # the left Jacobian of SO(3): exp(r + dr) = exp(A dr) exp(r)
        a = (
            np.eye(3)
            + (1.0 - np.cos(theta)) / theta**2 * wx
            + (theta - np.sin(theta)) / theta**3 * wx @ wx
        )
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    m = np.eye(24)
    m[18:21, 18:21] = a
    m[21:24, 18:21] = skew @ a
    return m @ cov @ m.T


def _column_labels(net: Network) -> list[tuple[object, ...]]:
    labels: list[tuple[object, ...]] = [
        ("frame", f, k) for f in range(len(net.R)) for k in range(6)
    ]
    if net.refine_sensor:
        labels += [("sensor", k) for k in range(6)]
    labels += [("intrinsic", c, n) for c, names in enumerate(net.free_intrinsics) for n in names]
    labels += [("image", i) for i in range(net.n_image_params)]
    labels += [("point", p, k) for p in range(len(net.X)) for k in range(3)]
    return labels


def consider_normals(
    net: Network, used: np.ndarray, calibration_cov: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(N_xc, C)`` of the calibration parameters not being estimated, or None when none are.

    ``N_xc`` (n_params, r): the normal-matrix columns of the r consider parameters against the
    network's unknowns (`network.jacobian` column order); ``C`` (r, r) their covariance.
    """
    cal = network_calibration_covariance(calibration_cov, net.assistant_from_main)
    var = np.diag(cal)
    # Intrinsics the calibration determined (a held k3 has zero variance), or free here.
    names = [
        tuple(
            n
            for i, n in enumerate(INTRINSIC_NAMES)
            if var[9 * c + i] > 0 or n in net.free_intrinsics[c]
        )
        for c in (0, 1)
    ]
    full = replace(net, free_intrinsics=(names[0], names[1]), refine_sensor=True)
    jac, _ = jacobian(full, used)
    labels = _column_labels(full)
    where = {lab: i for i, lab in enumerate(labels)}
    x_cols = np.array([where[lab] for lab in _column_labels(net)])
    consider: list[int] = []  # rows of `cal` (network order: intrinsics main, assistant, sensor)
    c_cols: list[int] = []
    for c in (0, 1):
        for n in names[c]:
            if n not in net.free_intrinsics[c]:
                consider.append(9 * c + INTRINSIC_NAMES.index(n))
                c_cols.append(where[("intrinsic", c, n)])
    if not net.refine_sensor:
        consider += list(range(18, 24))
        c_cols += [where[("sensor", k)] for k in range(6)]
    if not consider:
        return None
    n_xc = (jac[:, x_cols].T @ jac[:, c_cols]).toarray()
    return n_xc, cal[np.ix_(consider, consider)]


def _consider_covariance(
    net: Network, used: np.ndarray, inverse_xx: np.ndarray, calibration_cov: np.ndarray
) -> np.ndarray:
    """``S C S^T`` on the points (3P, 3P) for the calibration parameters not being estimated."""
    parts = consider_normals(net, used, calibration_cov)
    if parts is None:
        return np.zeros((3 * len(net.X),) * 2)
    n_xc, c_mat = parts
    sens = -inverse_xx[net.point_col0 :] @ n_xc  # (3P, n_consider)
    return sens @ c_mat @ sens.T


def datum_basis(X: np.ndarray, scale: bool) -> np.ndarray:
    """(3P, 6 or 7) infinitesimal rigid (+ scale) motions of points ``X`` (P, 3) about their
    centroid: translation x, y, z, rotation about x, y, z, then scale."""
    c = X - X.mean(axis=0)
    p = len(X)
    cols = []
    for k in range(3):
        v = np.zeros((p, 3))
        v[:, k] = 1.0
        cols.append(v.reshape(-1))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        cols.append(np.cross(e, c).reshape(-1))
    if scale:
        cols.append(c.reshape(-1))
    return np.stack(cols, 1)


def sigma0_of(res: np.ndarray, n_unknowns: int, scale_free: bool) -> tuple[float, int]:
    """(sigma0 a posteriori, redundancy) from the weighted residuals and the unknowns' count,
    with the datum defect of a free network (6, or 7 when the scale is free)."""
    redundancy = len(res) - n_unknowns + (7 if scale_free else 6)
    if redundancy <= 0:
        raise InputError(
            f"{len(res) // 2} observations cannot determine {n_unknowns} unknowns (no redundancy):"
            " too few observations are left (too few targets seen, or too many rejected: see"
            " adjust.reject_k and adjust.max_reject_fraction)"
        )
    return float(np.sqrt(res @ res / redundancy)), int(redundancy)


def network_sigma0(net: Network, used: np.ndarray, scale_free: bool) -> tuple[float, int]:
    """(sigma0 a posteriori, redundancy) of the adjusted network without its covariance (the
    same figures `network_covariance` reports; for adjust.compute_covariance = false)."""
    jac, res = jacobian(net, used)
    return sigma0_of(res, jac.shape[1], scale_free)


def network_covariance(
    net: Network,
    used: np.ndarray,
    datum_points: np.ndarray,
    scale_free: bool,
    calibration_cov: np.ndarray | None = None,
) -> NetworkCovariance:
    """Covariance of all points of ``net`` from the observations ``used`` (indices).

    Args:
        net: the adjusted network (its state is the linearisation point).
        used: observation indices that took part in the adjustment (not rejected).
        datum_points: point indices whose coordinates carry the inner constraints (the panel).
        scale_free: True when the rig's relative pose was refined (datum defect 7).
        calibration_cov: (24, 24) covariance of the calibration (`rig_quality`'s order), or
            None to treat the calibration as exact.
    """
    jac, res = jacobian(net, used)
    n_mat = (jac.T @ jac).toarray()
    m = n_mat.shape[0]
    sigma0, redundancy = sigma0_of(res, m, scale_free)
    defect = 7 if scale_free else 6
    diag = np.diag(n_mat).copy()
    if (diag <= 0).any():
        raise InputError(f"{int((diag <= 0).sum())} unknowns are not observed at all")
    d = 1.0 / np.sqrt(diag)  # Jacobi scaling: radians, mm and distortion terms differ by 1e6
    c = np.zeros((m, defect))
    rows = net.point_col0 + (3 * np.asarray(datum_points)[:, None] + np.arange(3)).reshape(-1)
    basis, _ = np.linalg.qr(datum_basis(net.X[datum_points], scale_free))
    c[rows] = basis
    cs = c * d[:, None]  # constraint C^T dx = 0 with dx = D dy: (D C)^T dy = 0
    cs /= np.linalg.norm(cs, axis=0)
    bordered = np.block([[n_mat * d[:, None] * d[None, :], cs], [cs.T, np.zeros((defect,) * 2)]])
    try:
        inverse = np.linalg.inv(bordered)
    except np.linalg.LinAlgError:
        inverse = np.full_like(bordered, np.nan)
    # A rank defect beyond the datum (a disconnected block of images, a point on one ray) makes
    # the bordered matrix singular; checking the inverse is cheaper than its condition number.
    check = np.abs(bordered @ inverse - np.eye(len(bordered))).max()
    if not np.isfinite(check) or check > 1e-6:
        raise InputError(
            "the network is not determined beyond its datum: disconnected images, "
            "or a point or frame with too few observations"
        )
    inverse_xx = inverse[:m, :m] * d[:, None] * d[None, :]
    pc = slice(net.point_col0, m)
    q_pts = inverse_xx[pc, pc] * sigma0**2
    share = 0.0
    if calibration_cov is not None:
        extra = _consider_covariance(net, used, inverse_xx, calibration_cov)
        share = float(np.trace(extra) / max(np.trace(extra) + np.trace(q_pts), 1e-300))
        q_pts = q_pts + extra
    q_pts = 0.5 * (q_pts + q_pts.T)
    return NetworkCovariance(q_pts, sigma0, int(redundancy), defect, share)


def bar_scale_gradient(
    X: np.ndarray, bar_ends: list[tuple[int, int, float, float]]
) -> tuple[np.ndarray, float]:
    """(3P,) d(relative scale correction)/d(point coordinates) of the bars' weighted scale fit
    (scaled frame), and the variance the certificates add to it."""
    grad = np.zeros(3 * len(X))
    lengths = np.array([np.linalg.norm(X[b] - X[a]) for a, b, _, _ in bar_ends])
    weights = np.array([1.0 / max(u, 1e-3) ** 2 for *_, u in bar_ends])
    denom = float(np.sum(weights * lengths**2))
    cert_var = 0.0
    for (a, b, _, u), m, w in zip(bar_ends, lengths, weights, strict=True):
        unit = (X[b] - X[a]) / m
        g = -w * m / denom  # d(relative scale)/d(measured length) at measured = certified
        grad[3 * b : 3 * b + 3] += g * unit
        grad[3 * a : 3 * a + 3] -= g * unit
        cert_var += (w * m / denom) ** 2 * u**2
    return grad, cert_var


def add_bar_scale_uncertainty(
    cov_mm2: np.ndarray,
    X: np.ndarray,
    panel: np.ndarray,
    bar_ends: list[tuple[int, int, float, float]],
) -> np.ndarray:
    """Panel covariance (3K, 3K) including the error of a scale taken from the bars.

    The points were scaled by the weighted fit of measured to certified bar lengths
    (`scale_bars.bar_scale_factor`), so each panel point also moves by ``ds * (x - centroid)``
    where ``ds`` depends linearly on the bar ends' errors (correlated with the panel's, hence
    the full transform ``T``) and on the certificates. The result is projected back onto the
    6-parameter inner datum of the panel (scale stays: the bars define it).

    Args:
        cov_mm2: (3P, 3P) covariance of all points, 7-parameter datum, already scaled.
        X: (P, 3) scaled points, mm; ``panel``: (K,) indices of the panel points.
        bar_ends: (index a, index b, certified_length_mm, certificate_u_mm) per bar used.
    """
    p = len(X)
    grad, cert_var = bar_scale_gradient(X, bar_ends)
    rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
    centred = (X[panel] - X[panel].mean(axis=0)).reshape(-1)
    t = np.zeros((len(rows), 3 * p))
    t[np.arange(len(rows)), rows] = 1.0
    t += np.outer(centred, grad)
    cov = t @ cov_mm2 @ t.T + cert_var * np.outer(centred, centred)
    g6, _ = np.linalg.qr(datum_basis(X[panel], scale=False))
    proj = np.eye(len(rows)) - g6 @ g6.T
    cov = proj @ cov @ proj
    return 0.5 * (cov + cov.T)


def axis_sigmas(cov_mm2: np.ndarray) -> np.ndarray:
    """(P, 3) standard deviations sx, sy, sz (mm) from a (3P, 3P) covariance."""
    return np.sqrt(np.clip(np.diag(cov_mm2), 0.0, None)).reshape(-1, 3)
