"""The diagnosis' statistics (`bench/real_centring_bias.py`): the regression of residual vectors
on displacement predictors with a sigma clustered by image, and the neighbouring residuals'
correlation in one image. Arrays: residuals and predictors (n, 2) px or residual / sigma.
"""

from __future__ import annotations

import numpy as np


def regress(r: np.ndarray, x: np.ndarray, cluster: np.ndarray) -> dict:
    """Least squares r (n, 2) = x (n, 2, k) beta; sigma of beta clustered by ``cluster``."""
    a = np.concatenate([x[:, 0, :], x[:, 1, :]], 0)
    b = np.concatenate([r[:, 0], r[:, 1]])
    cl = np.concatenate([cluster, cluster])
    nm = a.T @ a
    beta = np.linalg.solve(nm, a.T @ b)
    e = b - a @ beta
    inv = np.linalg.inv(nm)
    meat = np.zeros_like(nm)
    for c in np.unique(cl):
        s = a[cl == c].T @ e[cl == c]
        meat += np.outer(s, s)
    cov = inv @ meat @ inv
    fit = (a @ beta).reshape(2, -1).T
    return {
        "beta": beta,
        "sigma": np.sqrt(np.diag(cov)),
        "explained": 1.0 - float((e**2).sum() / (b**2).sum()),
        "fit": fit,
    }


def neighbour_correlation(
    image: np.ndarray,
    uv: np.ndarray,
    w: np.ndarray,
    lo: float = 30.0,
    hi: float = 120.0,
    normalise: bool = True,
    other: np.ndarray | None = None,
) -> float:
    """Mean over same-image pairs ``lo``-``hi`` px apart of w_i . w_j, over the mean |w|^2
    (``normalise``; else the mean itself: the field's covariance in w's units squared). With
    ``other`` (n, 2): the cross term (w_i . other_j + other_i . w_j) / 2 instead, unnormalised."""
    o = w if other is None else other
    num, cnt = 0.0, 0
    for i in np.unique(image):
        sel = np.flatnonzero(image == i)
        d = np.linalg.norm(uv[sel, None] - uv[None, sel], axis=2)
        a, b = np.nonzero(np.triu((d >= lo) & (d <= hi), 1))
        num += 0.5 * float((w[sel][a] * o[sel][b] + o[sel][a] * w[sel][b]).sum())
        cnt += len(a)
    cov = num / max(cnt, 1)
    return cov / float(np.mean((w**2).sum(1))) if normalise and other is None else cov
