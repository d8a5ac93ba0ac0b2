"""The adjusted network as arrays, its reprojection residuals and their analytic Jacobian.

pycolmap solves the bundle adjustment, but it exposes neither per-observation weights nor its
Jacobian, and its point covariance is conditional on fixed poses. The covariance (and the
weighted refinement) need the full Jacobian of our own camera model (`camera_model.project`),
so the network is mirrored here as plain arrays:

- frames: ``rig_from_world`` (F, 3, 3) rotations and (F, 3) translations, mm;
- ``assistant_from_main`` (4, 4) (the rig's only sensor offset; rig frame = main camera);
- intrinsics per camera (index 0 = main, 1 = assistant): fx, fy, cx, cy, k1, k2, p1, p2, k3;
- points (P, 3) mm; observations: frame, camera, point indices, u, v, sigma (px, our convention);
- optionally per-image intrinsics (`IMAGE_TERMS`, `adjust.per_image_intrinsics`): offsets of each
  station's image in each camera from its camera's values (a hand-held camera's focus or
  principal point that moves between exposures).

Parameter order in the Jacobian's columns: 6 per frame (left-multiplied rotation vector, rad,
then translation, mm: ``rig_from_world <- (exp(dtheta), dt) * rig_from_world``), then 6 for
the assistant's pose in the rig if refined (same left perturbation), then the free intrinsics
per camera (`INTRINSIC_NAMES` order), then the per-image offsets of the free images (row-major
(frame, camera), `image_terms` order within an image), then 3 per point (mm). Residual rows are
``(u_obs - u_pred) / sigma, (v_obs - v_pred) / sigma`` per observation, so ``J^T J`` is the
weighted normal matrix with unit a-priori variance.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from ivmp_core.geometry.kinematics import rotation_from_rotvec

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
DISTORTION_NAMES = INTRINSIC_NAMES[4:]
# Per-image intrinsics: "f" adds one offset to fx and fy (the principal distance), "cx", "cy".
IMAGE_TERMS = ("f", "cx", "cy")


@dataclass
class Network:
    """Mutable array mirror of an adjusted network; shapes in the module docstring."""

    R: np.ndarray  # (F, 3, 3) rig_from_world rotations
    t: np.ndarray  # (F, 3) rig_from_world translations, mm
    assistant_from_main: np.ndarray  # (4, 4)
    intrinsics: np.ndarray  # (2, 9) INTRINSIC_NAMES per camera
    X: np.ndarray  # (P, 3) points, mm
    frame: np.ndarray  # (n,) int frame index per observation
    camera: np.ndarray  # (n,) int 0 main / 1 assistant
    point: np.ndarray  # (n,) int point index
    uv: np.ndarray  # (n, 2) observed, px (our convention)
    sigma: np.ndarray  # (n,) px
    free_intrinsics: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())
    refine_sensor: bool = False
    # (n, 2, 2) or None: whitening of each observation's error shape beyond its sigma
    # (`observation_shapes`); None = isotropic, sigma alone.
    shape: np.ndarray | None = None
    # Per-image intrinsics (`IMAGE_TERMS` subset): ``image_offsets`` (F, 2, len(image_terms)) px
    # added to the camera's values for each station's image in each camera; ``image_free``
    # (F, 2) bool: the images whose offsets are unknowns (observed ones except one reference
    # image per camera, held at 0, so that a camera's value and its images' common offset are
    # not one degree of freedom twice; `centre_image_offsets` moves their mean into the camera).
    image_terms: tuple[str, ...] = ()
    image_offsets: np.ndarray | None = None
    image_free: np.ndarray | None = None
    _fixed: tuple[int, ...] = field(default=(), repr=False)

    @property
    def n_params(self) -> int:
        """Number of parameter columns (see module docstring)."""
        return self.point_col0 + 3 * len(self.X)

    @property
    def sensor_col0(self) -> int:
        return 6 * len(self.R)

    @property
    def intrinsic_col0(self) -> int:
        return self.sensor_col0 + (6 if self.refine_sensor else 0)

    @property
    def image_col0(self) -> int:
        return self.intrinsic_col0 + sum(len(f) for f in self.free_intrinsics)

    @property
    def n_image_params(self) -> int:
        if not self.image_terms or self.image_free is None:
            return 0
        return int(self.image_free.sum()) * len(self.image_terms)

    @property
    def point_col0(self) -> int:
        return self.image_col0 + self.n_image_params


def _effective_intrinsics(net: Network) -> np.ndarray:
    """(n, 9) intrinsics of each observation's image (the camera's plus its image's offsets)."""
    k = net.intrinsics[net.camera]
    if not net.image_terms or net.image_offsets is None:
        return k
    k = k.copy()
    off = net.image_offsets[net.frame, net.camera]
    for j, name in enumerate(net.image_terms):
        for col in (0, 1) if name == "f" else (INTRINSIC_NAMES.index(name),):
            k[:, col] += off[:, j]
    return k


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices [v]x."""
    z = np.zeros(len(v))
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], 1),
            np.stack([v[:, 2], z, -v[:, 0]], 1),
            np.stack([-v[:, 1], v[:, 0], z], 1),
        ],
        1,
    )


def camera_points(net: Network) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rig-frame and camera-frame coordinates (n, 3) of every observation and its sensor R."""
    pr = np.einsum("nij,nj->ni", net.R[net.frame], net.X[net.point]) + net.t[net.frame]
    sensor = np.stack([np.eye(4), net.assistant_from_main])[net.camera]
    pc = np.einsum("nij,nj->ni", sensor[:, :3, :3], pr) + sensor[:, :3, 3]
    return pr, pc, sensor[:, :3, :3]


def _project(net: Network, pc: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    k = _effective_intrinsics(net)
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = k.T
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    uv = np.stack([fx * xd + cx, fy * yd + cy], 1)
    parts = dict(x=x, y=y, r2=r2, radial=radial, xd=xd, yd=yd, fx=fx, fy=fy)
    parts.update(k1=k1, k2=k2, k3=k3, p1=p1, p2=p2)
    return uv, parts


def residuals_px(net: Network) -> np.ndarray:
    """(n, 2) observed minus predicted image coordinates, px (unweighted)."""
    _, pc, _ = camera_points(net)
    uv, _ = _project(net, pc)
    return net.uv - uv


def jacobian(net: Network, rows: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Weighted Jacobian (2m, n_params) of the predictions and weighted residuals (2m,).

    ``rows``: observation indices to include (default all), e.g. the used (not rejected) ones.
    Row 2i is u, 2i+1 is v of the i-th included observation.
    """
    sel = np.arange(len(net.uv)) if rows is None else np.asarray(rows, dtype=int)
    sub = replace(
        net,
        frame=net.frame[sel],
        camera=net.camera[sel],
        point=net.point[sel],
        uv=net.uv[sel],
        sigma=net.sigma[sel],
        shape=None if net.shape is None else net.shape[sel],
    )
    pr, pc, rs = camera_points(sub)
    uv, q = _project(sub, pc)
    x, y, r2, radial = q["x"], q["y"], q["r2"], q["radial"]
    k1, k2, k3, p1, p2, fx, fy = q["k1"], q["k2"], q["k3"], q["p1"], q["p2"], q["fx"], q["fy"]
    d_rad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    # d(xd, yd)/d(x, y): the Brown model's 2x2 Jacobian per observation.
    dxx = radial + 2.0 * x * x * d_rad + 2.0 * p1 * y + 6.0 * p2 * x
    dxy = 2.0 * x * y * d_rad + 2.0 * p1 * x + 2.0 * p2 * y
    dyy = radial + 2.0 * y * y * d_rad + 6.0 * p1 * y + 2.0 * p2 * x
    z = pc[:, 2]
    dn = np.zeros((len(z), 2, 3))  # d(x, y)/d(camera point)
    dn[:, 0, 0] = 1.0 / z
    dn[:, 0, 2] = -x / z
    dn[:, 1, 1] = 1.0 / z
    dn[:, 1, 2] = -y / z
    dd = np.stack([np.stack([dxx, dxy], 1), np.stack([dxy, dyy], 1)], 1)
    a = np.einsum("nij,njk->nik", dd, dn) * np.stack([fx, fy], 1)[:, :, None]
    a /= sub.sigma[:, None, None]  # d(uv)/d(camera point), weighted (n, 2, 3)
    blocks: list[tuple[np.ndarray, np.ndarray]] = []  # (values (n, 2, w), cols (n, w))
    d_rig = np.einsum("nij,njk->nik", a, rs)  # d(uv)/d(rig point)
    pose_cols = 6 * sub.frame[:, None] + np.arange(6)
    blocks.append((np.concatenate([-d_rig @ _skew_rows(pr), d_rig], 2), pose_cols))
    if sub.refine_sensor:
        is_a = (sub.camera == 1)[:, None, None]
        vals = np.concatenate([-a @ _skew_rows(pc), a], 2) * is_a
        blocks.append((vals, np.broadcast_to(net.sensor_col0 + np.arange(6), (len(z), 6))))
    col = net.intrinsic_col0
    basis = {
        "fx": (q["xd"], 0 * x),
        "fy": (0 * x, q["yd"]),
        "cx": (1 + 0 * x, 0 * x),
        "cy": (0 * x, 1 + 0 * x),
        "k1": (fx * x * r2, fy * y * r2),
        "k2": (fx * x * r2**2, fy * y * r2**2),
        "k3": (fx * x * r2**3, fy * y * r2**3),
        "p1": (fx * 2 * x * y, fy * (r2 + 2 * y * y)),
        "p2": (fx * (r2 + 2 * x * x), fy * 2 * x * y),
    }
    for cam, names in enumerate(sub.free_intrinsics):
        on = sub.camera == cam
        for name in names:
            du, dv = basis[name]
            vals = np.stack([du, dv], 1)[:, :, None] * (on / sub.sigma)[:, None, None]
            blocks.append((vals, np.full((len(z), 1), col)))
            col += 1
    if net.n_image_params:
        blocks.append(_image_block(net, sub, basis))
    d_world = np.einsum("nij,njk->nik", d_rig, net.R[sub.frame])
    blocks.append((d_world, net.point_col0 + 3 * sub.point[:, None] + np.arange(3)))
    n = len(z)
    if sub.shape is not None:  # each observation's 2 rows whitened by its error shape
        blocks = [(np.einsum("nij,njw->niw", sub.shape, vals), cols) for vals, cols in blocks]
    data, ri, ci = [], [], []
    for vals, cols in blocks:
        w = cols.shape[1]
        data.append(vals.reshape(-1))
        ri.append(np.repeat(np.arange(2 * n), w))
        ci.append(np.repeat(cols, 2, axis=0).reshape(-1))
    jac = sp.csr_matrix(
        (np.concatenate(data), (np.concatenate(ri), np.concatenate(ci))),
        shape=(2 * n, net.n_params),
    )
    res = whitened(sub, (sub.uv - uv) / sub.sigma[:, None]).reshape(-1)
    return jac, res


def _image_block(
    net: Network, sub: Network, basis: dict[str, tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobian values (n, 2, k) and columns (n, k) of the per-image offsets of ``sub``'s
    observations (a held image's observations get zeros)."""
    assert net.image_free is not None
    k = len(net.image_terms)
    rank = np.cumsum(net.image_free.reshape(-1)) - 1
    free = net.image_free[sub.frame, sub.camera]
    first = net.image_col0 + k * rank[2 * sub.frame + sub.camera]
    cols = np.where(free, first, net.image_col0)[:, None] + np.arange(k)
    vals = []
    for name in net.image_terms:
        du, dv = basis[name] if name != "f" else (basis["fx"][0], basis["fy"][1])
        vals.append(np.stack([du, dv], 1) * (free / sub.sigma)[:, None])
    return np.stack(vals, 2), cols


def whitened(net: Network, r: np.ndarray) -> np.ndarray:
    """(n, 2) residuals of every observation of ``net`` through its error shape (if any)."""
    return r if net.shape is None else np.einsum("nij,nj->ni", net.shape, r)


def observation_shapes(cov_px2: np.ndarray, sigma_px: np.ndarray) -> np.ndarray:
    """(n, 2, 2) whitening L^-1 of each observation's covariance over its sigma^2 (L L' = C / s^2).

    An elongated image ellipse is centred less precisely along its major axis (twice as
    badly at an axis ratio of 2-10 on the rendered demo), which extraction's covariance says and
    one sigma cannot. Rows whose covariance is not finite and positive definite get the
    identity (sigma alone).
    """
    cov = np.asarray(cov_px2, dtype=float) / np.asarray(sigma_px, dtype=float)[:, None, None] ** 2
    out = np.broadcast_to(np.eye(2), cov.shape).copy()
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    ok = np.isfinite(cov).all(axis=(1, 2)) & (a > 0) & (a * c - b * b > 1e-12 * a * c)
    l11 = np.sqrt(a[ok])
    l21 = b[ok] / l11
    l22 = np.sqrt(c[ok] - l21**2)
    out[ok, 0, 0] = 1.0 / l11
    out[ok, 0, 1] = 0.0
    out[ok, 1, 0] = -l21 / (l11 * l22)
    out[ok, 1, 1] = 1.0 / l22
    return out


def apply_step(net: Network, delta: np.ndarray) -> None:
    """Add a parameter step (column order of `jacobian`) to ``net`` in place."""
    for f in range(len(net.R)):
        rot = rotation_from_rotvec(delta[6 * f : 6 * f + 3])
        net.R[f] = rot @ net.R[f]
        net.t[f] = rot @ net.t[f] + delta[6 * f + 3 : 6 * f + 6]
    if net.refine_sensor:
        d = delta[net.sensor_col0 : net.sensor_col0 + 6]
        rot = rotation_from_rotvec(d[:3])
        s = net.assistant_from_main.copy()
        s[:3, :3] = rot @ s[:3, :3]
        s[:3, 3] = rot @ s[:3, 3] + d[3:]
        net.assistant_from_main = s
    col = net.intrinsic_col0
    for cam, names in enumerate(net.free_intrinsics):
        for name in names:
            net.intrinsics[cam, INTRINSIC_NAMES.index(name)] += delta[col]
            col += 1
    if net.n_image_params:
        assert net.image_offsets is not None and net.image_free is not None
        net.image_offsets[net.image_free] += delta[col : net.point_col0].reshape(
            -1, len(net.image_terms)
        )
    net.X += delta[net.point_col0 :].reshape(-1, 3)


def distance_rows(net: Network, distances: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Weighted Jacobian (k, n_params) and residuals (k,) of known point-to-point distances.

    ``distances``: (k, 4) rows (point a, point b, length mm, sigma mm), e.g. scale bars'
    certificates as observations of the adjustment (`bundle_adjustment`)."""
    a, b = distances[:, 0].astype(int), distances[:, 1].astype(int)
    length, sigma = distances[:, 2], distances[:, 3]
    d = net.X[b] - net.X[a]
    m = np.linalg.norm(d, axis=1)
    unit = d / (m * sigma)[:, None]
    k = len(distances)
    cols = net.point_col0 + np.concatenate([3 * b[:, None], 3 * a[:, None]], 1)[:, :, None]
    cols = (cols + np.arange(3)).reshape(k, 6)
    vals = np.concatenate([unit, -unit], 1)
    jac = sp.csr_matrix(
        (vals.reshape(-1), (np.repeat(np.arange(k), 6), cols.reshape(-1))),
        shape=(k, net.n_params),
    )
    return jac, (length - m) / sigma


def weighted_refinement(
    net: Network,
    used: np.ndarray,
    fixed_frame: int,
    iterations: int = 3,
    distances: np.ndarray | None = None,
) -> int:
    """Gauss-Newton on the sigma-weighted least squares of the ``used`` observations.

    pycolmap's adjustment weighs every observation alike (it has no per-observation weights);
    these steps move its optimum to the weighted one, which is the estimate the covariance
    describes. The gauge stays the same: ``fixed_frame``'s pose columns are held. Returns the
    number of steps taken (stops when the largest point step is below 1e-7 mm).
    ``distances``: known distances observed too (`distance_rows`), or None.
    """
    keep = np.ones(net.n_params, dtype=bool)
    keep[6 * fixed_frame : 6 * fixed_frame + 6] = False
    for k in range(iterations):
        jac, res = jacobian(net, used)
        if distances is not None and len(distances):
            jd, rd = distance_rows(net, distances)
            jac, res = sp.vstack([jac, jd]).tocsr(), np.concatenate([res, rd])
        j = jac[:, np.flatnonzero(keep)]
        n_mat = (j.T @ j).tocsc()
        g = j.T @ res
        d = sp.diags(1.0 / np.sqrt(np.maximum(n_mat.diagonal(), 1e-300)))
        step = np.zeros(net.n_params)
        # A relative 1e-10 damping bounds the step along a free scale (relative pose refined:
        # one fixed frame leaves 7 - 6 = 1 direction free) and is nothing elsewhere.
        scaled = (d @ n_mat @ d + 1e-10 * sp.identity(n_mat.shape[0])).tocsc()
        step[keep] = d @ spsolve(scaled, d @ g)
        apply_step(net, step)
        if np.abs(step[net.point_col0 :]).max(initial=0.0) < 1e-7:
            return k + 1
    return iterations
