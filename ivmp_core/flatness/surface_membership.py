"""Which measured targets lie on the inspected surface (and so enter the flatness).

Targets that are not on the surface -- raised coded targets on a fixture, the end targets of a
scale bar whose certificate was not given, targets on a frame -- turn a 1 mm panel into a 12 mm
or 200 mm "flatness". The test: fit a smooth low-order surface robustly (a polynomial of degree
`degree` in the coordinates of the principal plane, Tukey-biweight IRLS with a MAD scale, so a
few far-off targets get zero weight), then call a target off the surface when its residual
exceeds BOTH the stated limit `limit_mm` AND `k_sigma` times the residuals' robust scale (a
trimmed standard deviation, `trimmed_scale`). The limit
keeps a genuinely wavy or dented surface whole (its own scale grows with the deformation); the
k-sigma part keeps the rule from firing on a surface whose smooth model is poor.
`exclude` / `include` name targets to force out / in, overriding the test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.params import Params

FloatArray = NDArray[np.float64]
TUKEY_C = 4.685  # 95 % efficiency at the normal distribution
MAD_TO_SIGMA = 1.4826


class SurfaceParams(Params):
    """`[flatness.surface]`: the automatic on-surface test (see the module docstring)."""

    select: bool = Field(default=True, description="run the test (false: every target is kept)")
    limit_mm: float = Field(default=3.0, gt=0.0, description="smallest residual that excludes")
    k_sigma: float = Field(default=4.0, gt=0.0, description="residual / robust scale that excludes")
    degree: int = Field(default=2, ge=1, le=3, description="polynomial degree of the smooth fit")


class SurfaceSelectionParams(Params):
    """The test plus the user's overrides (`flatness.surface`, `flatness.exclude/include`)."""

    surface: SurfaceParams = SurfaceParams()
    exclude: tuple[str, ...] = ()
    include: tuple[str, ...] = ()


@dataclass(frozen=True)
class SurfaceSelection:
    """Outcome of `select_surface`, in input order.

    Attributes:
        on_surface: (n,) bool: the target enters the flatness.
        residual_mm: (n,) float64, mm: signed distance along the principal normal to the robust
            smooth surface (NaN when the test was not run).
        scale_mm: robust scale of `residual_mm` (`trimmed_scale`), mm (NaN when not run).
        threshold_mm: max(limit_mm, k_sigma x scale_mm), mm (NaN when not run).
        reasons: {target_id: reason} for every excluded target.
    """

    on_surface: NDArray[np.bool_]
    residual_mm: FloatArray
    scale_mm: float
    threshold_mm: float
    reasons: dict[str, str]


def _design(uv: FloatArray, degree: int) -> FloatArray:
    cols = [uv[:, 0] ** i * uv[:, 1] ** j for i in range(degree + 1) for j in range(degree + 1 - i)]
    return np.stack(cols, axis=1)


def fit_smooth_surface(xyz: FloatArray, degree: int, iterations: int = 30) -> FloatArray:
    """Robust smooth-surface residuals of points (n, 3) mm: residual_mm (n,).

    The frame is the principal plane of the points about their coordinate-wise median (a few
    far-off points barely tilt it); the surface is a polynomial height over that plane, fitted
    by iteratively reweighted least squares with Tukey's biweight and a MAD scale, started from
    an L1-like fit (weights 1/|r|) so the start is not pulled by outliers either.
    """
    centre = np.median(xyz, axis=0)
    _, _, vt = np.linalg.svd(xyz - centre, full_matrices=False)
    local = (xyz - centre) @ vt.T
    span = np.maximum(np.ptp(local[:, :2], axis=0), 1e-9)
    uv = (local[:, :2] - local[:, :2].mean(axis=0)) / span  # well-conditioned powers
    a = _design(uv, degree)
    h = local[:, 2]
    w = np.ones(len(h))
    r = h - np.median(h)
    scale = np.inf
    for it in range(iterations):
        sw = np.sqrt(w)
        coef, *_ = np.linalg.lstsq(a * sw[:, None], h * sw, rcond=None)
        r = h - a @ coef
        scale = max(MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r)))), 1e-9)
        if it < 3:
            w_new = 1.0 / np.maximum(np.abs(r), scale * 1e-3)
        else:
            z = r / (TUKEY_C * scale)
            w_new = np.where(np.abs(z) < 1.0, (1.0 - z**2) ** 2, 0.0)
        if it > 3 and np.allclose(w_new, w, atol=1e-9):
            break
        w = w_new
    return r


def trimmed_scale(residual_mm: FloatArray, trim: float = 3.0) -> float:
    """RMS about the median of the residuals within `trim` MAD-sigmas of it, mm.

    A MAD scale overstates the spread of a bounded (wave-like, arcsine) deviation 1.5x, which
    would let a raised target over a wave trough pass; the trimmed RMS is the standard
    deviation for those and within 2 % of sigma for Gaussian residuals; a few far-off targets
    are trimmed away."""
    centre = float(np.median(residual_mm))
    d = residual_mm - centre
    mad = MAD_TO_SIGMA * float(np.median(np.abs(d)))
    kept = d[np.abs(d) <= trim * mad] if mad > 0 else d[d == 0]
    return max(float(np.sqrt(np.mean(kept**2))) if len(kept) else 0.0, 1e-9)


def select_surface(
    target_ids: list[str], xyz: FloatArray, params: SurfaceSelectionParams
) -> SurfaceSelection:
    """Decide, per target, whether it is on the surface (see the module docstring).

    Args:
        target_ids: n target ids (str), the order of `xyz`.
        xyz: (n, 3) float64, mm, any frame.
        params: the test's limits and the overrides.

    Raises:
        InputError: an override names a target that is not measured, or one target is named in
            both lists.
    """
    ids = [str(t) for t in target_ids]
    known = set(ids)
    for key, names in (("exclude", params.exclude), ("include", params.include)):
        unknown = sorted(set(names) - known)
        if unknown:
            raise InputError(
                f"flatness.{key} names targets that were not measured: {', '.join(unknown[:10])}"
            )
    both = sorted(set(params.exclude) & set(params.include))
    if both:
        raise InputError(f"flatness.exclude and flatness.include both name {', '.join(both[:10])}")
    n = len(ids)
    on = np.ones(n, dtype=bool)
    residual = np.full(n, np.nan)
    scale = threshold = float("nan")
    reasons: dict[str, str] = {}
    s = params.surface
    n_coef = (s.degree + 1) * (s.degree + 2) // 2
    if s.select and n >= n_coef + 4:
        residual = fit_smooth_surface(np.asarray(xyz, dtype=np.float64), s.degree)
        scale = trimmed_scale(residual)
        threshold = max(s.limit_mm, s.k_sigma * scale)
        off = np.abs(residual) > threshold
        for j in np.flatnonzero(off).tolist():
            on[j] = False
            reasons[ids[j]] = (
                f"off the surface: {residual[j]:+.2f} mm from the robust degree-{s.degree} fit "
                f"(limit {s.limit_mm:g} mm and {s.k_sigma:g} x {scale:.3g} mm)"
            )
    include = set(params.include)
    exclude = set(params.exclude)
    for i, t in enumerate(ids):
        if t in include:
            on[i] = True
            reasons.pop(t, None)
        elif t in exclude:
            on[i] = False
            reasons[t] = "flatness.exclude"
    return SurfaceSelection(on, residual, float(scale), float(threshold), reasons)
