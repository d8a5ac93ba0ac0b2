"""What the real run's excess sigma0 is: the per-image residual field against candidate models.

    .venv/bin/python bench/real_residual_field.py --run RUN_ID   (IVMP_STORE: the store)

Reads the run's final adjustment as stored (its used observations, eccentricity-corrected, its
adjusted poses, points and self-calibrated rig: `real_network._adjusted_model`), mirrors it as a
`network.Network` (the run's free intrinsics fx fy cx cy k1 k2 p1 p2 k3 per camera and the
relative pose refined, anisotropic weights as the run), steps it to its weighted optimum, and
then re-adjusts it once per candidate model, with the candidate's parameters as further
unknowns of the same Gauss-Newton (poses, points, intrinsics and relative pose move too):

- per-image principal distance (one df per image; sum over a camera's images held at 0 so the
  camera's fx, fy keep their meaning), per-image principal point, both;
- higher radial terms (k4, k5 per camera: r^8, r^10), thin prism (s1..s4 per camera, OpenCV's:
  s1 r^2 + s2 r^4 in x, s3 r^2 + s4 r^4 in y), a sensor-unflatness field per camera (a radial
  displacement times a quadratic of the image position: x h, y h with h in {x, y, xy, x^2-y^2}).

The candidate terms are additive image displacements (px) linear in their parameters; for the
per-image principal distance and point they are exact (u is linear in fx and cx). Printed per
model: extra parameters, sigma0 (redundancy-corrected), residual RMS per axis, the correlation
of neighbouring residuals in one image at 30-120 px (the sigma-normalised residual vectors'
mean dot product over pairs, over their mean square), and per camera RMS(residual / sigma).
Nothing here was tuned: the candidate list was fixed before the first run of this script.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from real_network import stored_run_args  # noqa: E402

from ivmp_core.photogrammetry.colmap_model import to_network  # noqa: E402
from ivmp_core.photogrammetry.network import (  # noqa: E402
    INTRINSIC_NAMES,
    Network,
    apply_step,
    camera_points,
    jacobian,
    whitened,
)

# A term: (net, x, y) -> (values (n, 2, k) px per unit, column (n, k) in 0..K-1, K, constraints
# (c, K) rows that must stay 0).
Term = Callable[[Network, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, int, np.ndarray]]


def _images(net: Network) -> tuple[np.ndarray, int]:
    img = 2 * net.frame + net.camera
    uniq, inv = np.unique(img, return_inverse=True)
    return inv, len(uniq)


def _per_image(kind: str) -> Term:
    def term(net: Network, x: np.ndarray, y: np.ndarray):
        inv, m = _images(net)
        k = net.intrinsics[net.camera]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k[:, 4] + r2 * (k[:, 5] + r2 * k[:, 8]))
        xd = x * radial + 2 * k[:, 6] * x * y + k[:, 7] * (r2 + 2 * x * x)
        yd = y * radial + k[:, 6] * (r2 + 2 * y * y) + 2 * k[:, 7] * x * y
        one, zero = np.ones_like(x), np.zeros_like(x)
        fx, fy = k[:, 0], k[:, 1]
        basis = {
            "f": [(xd, yd)],
            "pp": [(one, zero), (zero, one)],
            "k1": [(fx * x * r2, fy * y * r2)],
            # the rest of an affine image (f and pp apart): aspect and shear
            "affine": [(fx * x, -fy * y), (fx * y, zero), (zero, fy * x)],
            # an upper bound: every quadratic field of the image position, per axis
            "quadratic": [(g, zero) for g in (fx * x * x, fx * x * y, fx * y * y)]
            + [(zero, g) for g in (fy * x * x, fy * x * y, fy * y * y)],
        }[kind]
        w = len(basis)
        vals = np.stack([np.stack(b, 1) for b in basis], 2)  # (n, 2, w)
        cols = w * inv[:, None] + np.arange(w)
        # Per camera and term the images' offsets sum to 0 (the camera's value is their mean).
        cam_of = np.zeros(m, dtype=int)
        cam_of[inv] = net.camera
        cons = np.zeros((2 * w, w * m))
        for c in range(2):
            for j in range(w):
                cons[c * w + j, w * np.flatnonzero(cam_of == c) + j] = 1.0
        return vals, cols, w * m, cons

    return term


def _per_camera(fields: Callable[[np.ndarray, np.ndarray], list[np.ndarray]]) -> Term:
    """Per camera, displacements (fx * gx, fy * gy) with (gx, gy) pairs from ``fields``."""

    def term(net: Network, x: np.ndarray, y: np.ndarray):
        g = fields(x, y)  # list of (gx, gy) pairs flattened: [gx0, gy0, gx1, gy1, ...]
        w = len(g) // 2
        k = net.intrinsics[net.camera]
        vals = np.stack(
            [np.stack([k[:, 0] * g[2 * j], k[:, 1] * g[2 * j + 1]], 1) for j in range(w)], 2
        )
        cols = w * net.camera[:, None] + np.arange(w)
        return vals, cols, 2 * w, np.zeros((0, 2 * w))

    return term


def _radial_high(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    r2 = x * x + y * y
    return [x * r2**4, y * r2**4, x * r2**5, y * r2**5]


def _thin_prism(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    r2, z = x * x + y * y, np.zeros_like(x)
    return [r2, z, r2 * r2, z, z, r2, z, r2 * r2]


def _unflat(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    out = []
    for h in (x, y, x * y, x * x - y * y):
        out += [x * h, y * h]
    return out


def _both(a: Term, b: Term) -> Term:
    def term(net: Network, x: np.ndarray, y: np.ndarray):
        va, ca, ka, sa = a(net, x, y)
        vb, cb, kb, sb = b(net, x, y)
        cons = np.zeros((len(sa) + len(sb), ka + kb))
        cons[: len(sa), :ka], cons[len(sa) :, ka:] = sa, sb
        return np.concatenate([va, vb], 2), np.concatenate([ca, cb + ka], 1), ka + kb, cons

    return term


MODELS: dict[str, Term | None] = {
    "run's model (fx fy cx cy k1 k2 p1 p2 k3, relative pose)": None,
    "+ per-image principal distance": _per_image("f"),
    "+ per-image principal point": _per_image("pp"),
    "+ per-image principal distance and point": _both(_per_image("f"), _per_image("pp")),
    "+ per-image principal distance, point and k1": _both(
        _both(_per_image("f"), _per_image("pp")), _per_image("k1")
    ),
    "+ per-image principal distance, point and affinity": _both(
        _both(_per_image("f"), _per_image("pp")), _per_image("affine")
    ),
    "+ per-image f, point, affinity and a quadratic field (upper bound)": _both(
        _both(_both(_per_image("f"), _per_image("pp")), _per_image("affine")),
        _per_image("quadratic"),
    ),
    "+ higher radial k4 k5": _per_camera(_radial_high),
    "+ thin prism s1..s4": _per_camera(_thin_prism),
    "+ sensor unflatness (4 per camera)": _per_camera(_unflat),
}


def _xy(net: Network) -> tuple[np.ndarray, np.ndarray]:
    _, pc, _ = camera_points(net)
    return pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]


def _weighted(net: Network, vals: np.ndarray) -> np.ndarray:
    v = vals / net.sigma[:, None, None]
    return v if net.shape is None else np.einsum("nij,njw->niw", net.shape, v)


def _field(net: Network, term: Term | None, theta: np.ndarray) -> np.ndarray:
    """(n, 2) px the candidate terms add to the prediction."""
    if term is None or not len(theta):
        return np.zeros((len(net.uv), 2))
    vals, cols, _, _ = term(net, *_xy(net))
    return np.einsum("niw,nw->ni", vals, theta[cols])


def adjust_with(net: Network, fixed: int, term: Term | None, steps: int = 12) -> dict:
    """Gauss-Newton of ``net`` (in place) with the candidate's terms; the fit's figures."""
    theta = np.zeros(0)
    n_cons = 0
    for _ in range(steps):
        jac, _ = jacobian(net)
        field = _field(net, term, theta)
        res = whitened(net, (net.uv - _pred(net) - field) / net.sigma[:, None]).reshape(-1)
        blocks, rhs = [jac], [res]
        if term is not None:
            vals, cols, k, cons = term(net, *_xy(net))
            if not len(theta):
                theta = np.zeros(k)
            w = _weighted(net, vals)
            n = len(net.uv)
            rows = np.repeat(np.arange(2 * n), w.shape[2])
            jt = sp.csr_matrix(
                (w.reshape(-1), (rows, np.repeat(cols, 2, axis=0).reshape(-1))), shape=(2 * n, k)
            )
            blocks = [sp.hstack([jac, jt])]
            if len(cons):
                big = 1e4  # a constraint: its rows weigh as 1e-4 px observations
                blocks.append(sp.hstack([sp.csr_matrix((len(cons), jac.shape[1])), big * cons]))
                rhs.append(-big * cons @ theta)
            n_cons = len(cons)
        j = sp.vstack(blocks).tocsr()
        r = np.concatenate(rhs)
        keep = np.ones(j.shape[1], dtype=bool)
        keep[6 * fixed : 6 * fixed + 6] = False
        jk = j[:, np.flatnonzero(keep)]
        nm = (jk.T @ jk).tocsc()
        d = sp.diags(1.0 / np.sqrt(np.maximum(nm.diagonal(), 1e-300)))
        step = np.zeros(j.shape[1])
        step[keep] = d @ spsolve(
            (d @ nm @ d + 1e-10 * sp.identity(nm.shape[0])).tocsc(), d @ (jk.T @ r)
        )
        apply_step(net, step[: net.n_params])
        theta = theta + step[net.n_params :]
    field = _field(net, term, theta)
    e = net.uv - _pred(net) - field
    w = whitened(net, e / net.sigma[:, None])
    k = len(theta) - n_cons
    redundancy = 2 * len(e) - (net.n_params - 7) - k  # datum: 6 held + 1 free scale
    return {
        "extra": k,
        "sigma0": float(np.sqrt((w**2).sum() / redundancy)),
        "rms_uv": np.sqrt(np.mean(e**2, axis=0)),
        "corr": _neighbour_correlation(net, w),
        "ratio": [float(np.sqrt(np.mean(w[net.camera == c] ** 2))) for c in (0, 1)],
        "theta": theta,
    }


def _pred(net: Network) -> np.ndarray:
    from ivmp_core.photogrammetry.network import residuals_px

    return net.uv - residuals_px(net)


def _neighbour_correlation(
    net: Network, w: np.ndarray, lo: float = 30.0, hi: float = 120.0
) -> float:
    """Mean over same-image pairs ``lo``-``hi`` px apart of w_i . w_j, over the mean |w|^2."""
    inv, m = _images(net)
    num, cnt = 0.0, 0
    for i in range(m):
        sel = np.flatnonzero(inv == i)
        uv, wi = net.uv[sel], w[sel]
        dist = np.linalg.norm(uv[:, None] - uv[None], axis=2)
        a, b = np.nonzero(np.triu((dist >= lo) & (dist <= hi), 1))
        num += float((wi[a] * wi[b]).sum())
        cnt += len(a)
    return num / max(cnt, 1) / float(np.mean((w**2).sum(1)))


def print_run(dirs: dict[str, Path], summary: dict) -> None:
    """The run's own figures: its model, sigma0, residual RMS, rejections, QA, flatness."""
    import pandas as pd

    res = pd.read_parquet(dirs["adjust"] / "residuals.parquet")
    used = res[res["used"]]
    qa = pd.read_parquet(dirs["adjust"] / "qa.parquet")
    flat = json.loads((dirs["flatness"] / "summary.json").read_text())
    failed = [str(g) for g in qa.loc[~qa["passed"], "gate"]] or ["none"]
    per_image = (summary.get("per_image_intrinsics") or {}).get("terms", [])
    print(
        f"the run: per-image intrinsics {per_image or 'none'}; sigma0 {summary['sigma0']:.3f}; "
        f"residual RMS du / dv {np.sqrt(np.mean(used['du_px'] ** 2)):.4f} / "
        f"{np.sqrt(np.mean(used['dv_px'] ** 2)):.4f} px; rejected {summary['n_rejected']} of "
        f"{len(res)} ({100 * summary['n_rejected'] / max(len(res), 1):.2f} %); QA failed: "
        f"{', '.join(failed)}; flatness {flat['flatness_mm']:.4f} u {flat['flatness_u_mm']:.4f} "
        f"(scale {flat.get('scale')}); excluded {flat.get('excluded_target_ids')}"
    )


def main() -> None:
    args, dirs, model, rig = stored_run_args(__doc__, steps=12)
    free = INTRINSIC_NAMES
    base, _, stations = to_network(model, rig, (free, free), True, True)
    counts = np.bincount(base.frame)
    fixed = int(np.argmax(counts))
    summary = json.loads((dirs["adjust"] / "adjust_summary.json").read_text())
    print(
        f"run {args.run}: {len(base.uv)} used observations, {len(base.X)} points, "
        f"{len(base.R)} stations; the run's sigma0 {summary['sigma0']:.3f}"
    )
    print_run(dirs, summary)
    print(
        "| model | extra parameters | sigma0 | RMS du / dv px | neighbour corr. 30-120 px | "
        "RMS(res/sigma) main / assistant |"
    )
    print("|---|---|---|---|---|---|")
    fits = {}
    for label, term in MODELS.items():
        net = replace(
            base,
            R=base.R.copy(),
            t=base.t.copy(),
            X=base.X.copy(),
            intrinsics=base.intrinsics.copy(),
            assistant_from_main=base.assistant_from_main.copy(),
        )
        fit = adjust_with(net, fixed, term, args.steps)
        fits[label] = fit
        print(
            f"| {label} | {fit['extra']} | {fit['sigma0']:.3f} | {fit['rms_uv'][0]:.4f} / "
            f"{fit['rms_uv'][1]:.4f} | {fit['corr']:.2f} | {fit['ratio'][0]:.2f} / "
            f"{fit['ratio'][1]:.2f} |",
            flush=True,
        )
    for label in ("+ per-image principal distance", "+ per-image principal point"):
        th = fits[label]["theta"]
        print(
            f"{label}: offsets px, RMS {np.sqrt(np.mean(th**2)):.3f}, max |.| {np.abs(th).max():.3f}"
        )


if __name__ == "__main__":
    main()
