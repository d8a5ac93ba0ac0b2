"""Uncertainty of the flatness figures by Monte Carlo propagation (GUM Supplement 1).

The measured points x (n, 3) come with a covariance: the full (3n, 3n) matrix of the adjustment
(free-network datum, x, y, z per point in point order) or independent per-axis sigmas. Each draw
x + L z (L L^T = covariance, z standard normal) is evaluated exactly like the measurement
(minimum zone, hull-reduced, and the LSQ peak-to-valley), for the whole set and per panel.
Correlations are kept: a common-mode (datum) error moves every point together and leaves the
flatness unchanged, so it must not inflate the uncertainty.

Why the estimate and the interval are bias-corrected: the minimum zone is the width of the
extreme points, so noise makes it larger on average (a max of noisy values is biased upwards),
most when many points compete for the extremes (a cylindrical bow: whole rows of targets share
the extreme height). The draws, which add a second dose of the same noise on top of the
measured points, show the effect: their mean exceeds the measured figure F by b_mc. The bias
of F itself is estimated as bias = b_mc / (sqrt(2) - 1): where the bias matters it grows like
the noise's standard deviation (the width of a max of competing noisy values), and the draws
see noise variance 2 sigma^2 against the measurement's sigma^2, so b_mc = (sqrt(2) - 1) bias;
where the extremes are well separated b_mc and bias are both ~0. (Using b_mc itself, the
plain bootstrap correction, leaves ~60 % of the bias in: bench/coverage.py.) The corrected
estimate is F - bias. The correction carries a standard uncertainty u_bias = 0.3 bias
(`U_BIAS_FRACTION`), from two measured parts (bench/coverage.py, 100 repetitions per regime,
observation-level and covariance modes): the estimate varies from one measurement to the next
by 0.18-0.24 of itself (it depends on which points happen to compete), and the sqrt growth it
assumes overstates the bias by 4-39 % where the extremes are partly separated (there the bias
grows faster than sigma); sqrt(0.22^2 + 0.2^2) ~ 0.3. (0.4 bias over-covered the waves regime,
100 %; a rectangular [0, 2 bias], bias / sqrt(3), over-covered three of six regimes; fitting the
growth exponent from a second, wider set of draws doubled the estimate's spread, 0.37-0.48, and
under-covered, 75-87 %.) The standard uncertainty
`u_mm` combines the spread of the draws `u_mc_mm` with u_bias; the 95 % interval is the
reflected (basic bootstrap) interval about the corrected estimate, each side widened in
quadrature by 1.96 u_bias. GUM S1's plain probabilistically symmetric interval [q2.5, q97.5]
of the draws is reported beside it (`mc_interval_mm`): it is centred on F + b_mc, above F,
while the truth lies below F, so it under-covers whenever the bias is not negligible against u.
Coverage of both is measured in bench/coverage.py.

Positive semi-definiteness: a covariance from an adjustment is PSD up to round-off, and a
free-network one is singular (7 datum directions), so eigenvalues slightly below zero are
normal. Rule: with lambda_max the largest eigenvalue, eigenvalues >= -psd_rel_tol * lambda_max
are accepted (and those <= psd_rel_tol * lambda_max are treated as zero); anything more negative
is an InputError. The matrix must also be symmetric to psd_rel_tol * max|C|.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.flatness.minimum_zone import minimum_zone
from ivmp_core.flatness.plane_fit import FloatArray, fit_plane
from ivmp_core.params import Params

Method = Literal["exact", "lsq"]
Source = Literal["covariance", "sigmas"]
# Draws are generated and evaluated in blocks of this many, to bound memory at large n.
_BLOCK = 256
_METHODS: tuple[Method, Method] = ("exact", "lsq")
# bias / b_mc when the bias grows like the noise's standard deviation (module docstring).
BIAS_SCALE = 1.0 / (np.sqrt(2.0) - 1.0)
# u_bias / bias: spread and model error of the bias estimate, measured (module docstring).
U_BIAS_FRACTION = 0.3


class UncertaintyParams(Params):
    """Monte Carlo settings (TOML section `flatness.uncertainty`)."""

    enabled: bool = Field(default=True, description="compute the uncertainty when sigmas exist")
    draws: int = Field(default=1000, ge=50, le=200_000, description="Monte Carlo trials M")
    seed: int = Field(default=0, ge=0, le=2**32 - 1, description="random seed of the draws")
    psd_rel_tol: float = Field(
        default=1e-9,
        gt=0.0,
        le=1e-3,
        description="eigenvalues >= -psd_rel_tol * largest are round-off, not an error",
    )


@runtime_checkable
class PointSampler(Protocol):
    """Joint draws of the n points' errors without a dense covariance (a large network's
    factored covariance, `photogrammetry.factored_covariance`): ``draw(rng, m)`` -> (m, n, 3)
    mm, from ``rng`` alone; ``rank`` and ``min_eigenvalue_mm2`` as reported."""

    @property
    def n_points(self) -> int: ...
    @property
    def rank(self) -> int: ...
    @property
    def min_eigenvalue_mm2(self) -> float: ...

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray: ...


# Frozen, so one shared default instance is safe.
DEFAULT_UNCERTAINTY = UncertaintyParams()


@dataclass(frozen=True)
class FigureUncertainty:
    """Monte Carlo result for one figure (method) of one scope ('all' or a panel label).

    Attributes:
        scope, method: 'all' or the panel label; 'exact' (minimum zone) or 'lsq' (P-V).
        value_mm: the figure of the measured points, mm.
        u_mm: standard uncertainty of the corrected estimate: u_mc_mm and u_bias_mm combined, mm.
        u_mc_mm: standard deviation of the draws (GUM S1's standard uncertainty), mm.
        u_bias_mm: standard uncertainty of the bias correction, U_BIAS_FRACTION x bias_mm, mm.
        mc_mean_mm: mean of the draws, mm.
        mc_bias_mm: mc_mean_mm - value_mm, mm.
        bias_mm: estimated noise bias of value_mm: max(0, mc_bias_mm) / (sqrt(2) - 1), mm.
        corrected_mm: value_mm - bias_mm, clamped at 0: the estimate of the true figure, mm.
        ci95_mm: (low, high) bias-corrected 95 % coverage interval for the true figure, mm.
        mc_interval_mm: (low, high) GUM S1 probabilistically symmetric 95 % interval of the
            draws themselves (not bias-corrected), mm.
        draws: Monte Carlo trials.
    """

    scope: str
    method: Method
    value_mm: float
    u_mm: float
    u_mc_mm: float
    u_bias_mm: float
    mc_mean_mm: float
    mc_bias_mm: float
    bias_mm: float
    corrected_mm: float
    ci95_mm: tuple[float, float]
    mc_interval_mm: tuple[float, float]
    draws: int


@dataclass(frozen=True)
class FlatnessUncertainty:
    """All figures' Monte Carlo results, with what they came from."""

    figures: tuple[FigureUncertainty, ...]
    source: Source
    draws: int
    seed: int
    rank: int
    min_eigenvalue_mm2: float

    def get(self, scope: str = "all", method: Method = "exact") -> FigureUncertainty:
        for f in self.figures:
            if f.scope == scope and f.method == method:
                return f
        raise KeyError(f"no uncertainty for scope {scope!r} method {method!r}")

    def summary_keys(self, scope: str = "all") -> dict[str, Any]:
        """JSON keys for one scope (contract 10: flatness_u_mm, flatness_ci95_mm, and more)."""
        out: dict[str, Any] = {}
        for method, prefix in (("exact", "flatness"), ("lsq", "lsq_flatness")):
            f = self.get(scope, method)  # type: ignore[arg-type]
            out[f"{prefix}_u_mm"] = f.u_mm
            out[f"{prefix}_u_mc_mm"] = f.u_mc_mm
            out[f"{prefix}_ci95_mm"] = list(f.ci95_mm)
            out[f"{prefix}_bias_mm"] = f.bias_mm
            out[f"{prefix}_corrected_mm"] = f.corrected_mm
            out[f"{prefix}_mc_interval_mm"] = list(f.mc_interval_mm)
        return out

    def describe(self) -> dict[str, Any]:
        return {
            "method": "Monte Carlo (GUM Supplement 1), noise bias corrected (see flatness.uncertainty)",
            "source": self.source,
            "draws": self.draws,
            "seed": self.seed,
            "covariance_rank": self.rank,
            "min_eigenvalue_mm2": self.min_eigenvalue_mm2,
        }


def covariance_factor(cov_mm2: ArrayLike, psd_rel_tol: float = 1e-9) -> tuple[FloatArray, float]:
    """L (m, r) with L L^T = cov over its positive eigen-directions, and the smallest eigenvalue.

    Raises InputError when cov is not square, not finite, not symmetric or not PSD (rule in the
    module docstring).
    """
    c = np.asarray(cov_mm2, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise InputError(f"covariance must be a square matrix; got shape {c.shape}")
    if not np.isfinite(c).all():
        raise InputError("covariance has non-finite entries")
    scale = float(np.abs(c).max()) if c.size else 0.0
    asym = float(np.abs(c - c.T).max()) if c.size else 0.0
    if asym > psd_rel_tol * scale:
        raise InputError(f"covariance is not symmetric (max |C - C^T| = {asym:.3g} mm^2)")
    lam, vec = np.linalg.eigh(0.5 * (c + c.T))
    lam_max = max(float(lam[-1]), 0.0) if lam.size else 0.0
    lam_min = float(lam[0]) if lam.size else 0.0
    tol = psd_rel_tol * lam_max
    if lam_min < -tol:
        raise InputError(
            f"covariance is not positive semi-definite: eigenvalue {lam_min:.3g} mm^2 below "
            f"-{tol:.3g} (= {psd_rel_tol:g} x the largest, the round-off allowance)"
        )
    keep = lam > tol
    return vec[:, keep] * np.sqrt(lam[keep]), lam_min


def _sigmas_factor(sigmas_mm: ArrayLike, n: int) -> FloatArray:
    s = np.asarray(sigmas_mm, dtype=np.float64)
    if s.shape != (n, 3):
        raise InputError(f"sigmas must have shape ({n}, 3) like the points; got {s.shape}")
    bad = ~np.isfinite(s) | (s < 0)
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        raise InputError(
            f"sigma {'xyz'[col]} of point {row} is {s[row, col]!r}; need a finite value >= 0"
        )
    return s.reshape(-1)


def _figures(points: FloatArray) -> tuple[float, float]:
    fit = fit_plane(points)
    return minimum_zone(points, fit).flatness_mm, fit.flatness_mm


def _summarise(scope: str, method: Method, value: float, draws: FloatArray) -> FigureUncertainty:
    lo, hi = (float(q) for q in np.quantile(draws, [0.025, 0.975]))
    mean = float(draws.mean())
    mc_bias = mean - value
    bias = max(0.0, mc_bias) * BIAS_SCALE
    u_bias = U_BIAS_FRACTION * bias
    u_mc = float(draws.std(ddof=1))
    corrected = value - bias
    below = float(np.hypot(hi - mean, 1.96 * u_bias))
    above = float(np.hypot(mean - lo, 1.96 * u_bias))
    return FigureUncertainty(
        scope=scope,
        method=method,
        value_mm=value,
        u_mm=float(np.hypot(u_mc, u_bias)),
        u_mc_mm=u_mc,
        u_bias_mm=float(u_bias),
        mc_mean_mm=mean,
        mc_bias_mm=mc_bias,
        bias_mm=bias,
        corrected_mm=max(0.0, corrected),
        ci95_mm=(max(0.0, corrected - below), max(0.0, corrected + above)),
        mc_interval_mm=(lo, hi),
        draws=len(draws),
    )


def _panel_members(panel: ArrayLike | None, n: int) -> dict[str, NDArray[np.intp]]:
    if panel is None:
        return {}
    labels = np.asarray(panel)
    if labels.shape != (n,):
        raise InputError(f"panel labels must have shape ({n},); got {labels.shape}")
    names, inverse = np.unique(labels, return_inverse=True)
    return {
        str(name.item() if hasattr(name, "item") else name): np.flatnonzero(inverse == k)
        for k, name in enumerate(names)
    }


def _block_figures(
    points: FloatArray, scopes: dict[str, NDArray[np.intp] | None], deltas: FloatArray
) -> dict[str, FloatArray]:
    """(minimum zone, LSQ P-V) of every scope for each draw `points + deltas[k]`; (m, 2) each."""
    n = len(points)
    out = {s: np.empty((len(deltas), 2)) for s in scopes}
    for k, delta in enumerate(deltas):
        drawn = points + delta.reshape(n, 3)
        for s, idx in scopes.items():
            out[s][k] = _figures(drawn if idx is None else drawn[idx])
    return out


def flatness_uncertainty(
    points_mm: ArrayLike,
    params: UncertaintyParams = DEFAULT_UNCERTAINTY,
    *,
    covariance_mm2: ArrayLike | PointSampler | None = None,
    sigmas_mm: ArrayLike | None = None,
    panel: ArrayLike | None = None,
    progress: Callable[[int, int], None] | None = None,
    map_blocks: Callable[[Callable[[FloatArray], Any], list[FloatArray]], Iterable[Any]] = map,
) -> FlatnessUncertainty:
    """Monte Carlo uncertainty of the exact minimum zone and the LSQ P-V, whole set and per panel.

    Args:
        points_mm: (n, 3) float64 measured points, mm (validated as for evaluate_flatness).
        params: draws, seed, PSD tolerance.
        covariance_mm2: (3n, 3n) covariance, mm^2, coordinates ordered x0, y0, z0, x1, ...,
            or a `PointSampler` of the n points (a large network's factored covariance).
        sigmas_mm: (n, 3) independent 1-sigma of x, y, z, mm (used when no covariance).
        panel: optional (n,) panel labels; each panel's figures are propagated too.
        progress: called as progress(done, total) after each block of draws.
        map_blocks: ``map``-like (function, blocks) -> results in order; the builtin by
            default, a process pool's map to evaluate blocks of draws on several cores.
    Returns:
        FlatnessUncertainty; identical for identical inputs and seed.
    Raises:
        InputError: neither or both of covariance/sigmas, wrong shapes, a covariance that is not
            PSD (see module docstring), a negative or non-finite sigma.
    """
    points = np.asarray(points_mm, dtype=np.float64)
    n = len(points)
    if (covariance_mm2 is None) == (sigmas_mm is None):
        raise InputError("flatness uncertainty needs exactly one of a covariance or sigmas")
    factor: FloatArray | None = None
    scale: FloatArray | None = None
    sampler: PointSampler | None = None
    if isinstance(covariance_mm2, PointSampler):
        if covariance_mm2.n_points != n:
            raise InputError(
                f"covariance is of {covariance_mm2.n_points} points, expected {n} points"
            )
        sampler = covariance_mm2
        rank, lam_min, source = sampler.rank, sampler.min_eigenvalue_mm2, "covariance"
    elif covariance_mm2 is not None:
        cov = np.asarray(covariance_mm2, dtype=np.float64)
        if cov.shape != (3 * n, 3 * n):
            raise InputError(
                f"covariance is {cov.shape}, expected ({3 * n}, {3 * n}) for {n} points"
            )
        factor, lam_min = covariance_factor(cov, params.psd_rel_tol)
        rank, source = factor.shape[1], "covariance"
    else:
        assert sigmas_mm is not None
        scale = _sigmas_factor(sigmas_mm, n)
        rank, lam_min, source = int((scale > 0).sum()), float((scale**2).min()), "sigmas"
    scopes: dict[str, NDArray[np.intp] | None] = {"all": None, **_panel_members(panel, n)}
    values = {s: _figures(points if idx is None else points[idx]) for s, idx in scopes.items()}
    out = {s: np.empty((params.draws, 2)) for s in scopes}
    rng = np.random.default_rng(params.seed)
    # The draws come from one generator in order, so the blocks are the same wherever they
    # are evaluated; `map_blocks` (e.g. a process pool's map) only decides where.
    starts = list(range(0, params.draws, _BLOCK))
    blocks = []
    for start in starts:
        m = min(_BLOCK, params.draws - start)
        if sampler is not None:
            blocks.append(sampler.draw(rng, m).reshape(m, 3 * n))
        elif factor is not None:
            blocks.append(rng.standard_normal((m, factor.shape[1])) @ factor.T)
        else:
            assert scale is not None
            blocks.append(rng.standard_normal((m, 3 * n)) * scale)
    evaluate = functools.partial(_block_figures, points, scopes)
    for start, figures_of_block in zip(starts, map_blocks(evaluate, blocks), strict=True):
        for s in scopes:
            out[s][start : start + len(figures_of_block[s])] = figures_of_block[s]
        if progress is not None:
            progress(start + len(figures_of_block["all"]), params.draws)
    figures = tuple(
        _summarise(s, method, values[s][col], out[s][:, col])
        for s in scopes
        for col, method in enumerate(_METHODS)
    )
    return FlatnessUncertainty(
        figures=figures,
        source=source,  # type: ignore[arg-type]
        draws=params.draws,
        seed=params.seed,
        rank=int(rank),
        min_eigenvalue_mm2=lam_min,
    )
