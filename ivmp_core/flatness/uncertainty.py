"""Uncertainty of the flatness figures by Monte Carlo propagation (GUM Supplement 1).

The measured points x (n, 3) come with a covariance: the full (3n, 3n) matrix of the adjustment
(free-network datum, x, y, z per point in point order) or independent per-axis sigmas. Each draw
x + L z (L L^T = covariance, z standard normal) is evaluated exactly like the measurement
(minimum zone, hull-reduced, and the LSQ peak-to-valley), for the whole set and per panel.
Correlations are kept: a common-mode (datum) error moves every point together and leaves the
flatness unchanged, so it must not inflate the uncertainty.

The estimate, the standard uncertainty and the 95 % coverage interval are made from the draws
in `ivmp_core.flatness.coverage_interval` (noise-bias correction, the noise-dominated case,
Monte Carlo standard errors).

Adaptive Monte Carlo (GUM S1 7.9, `adaptive`): a verdict must not depend on how many draws
luck needed. The first `draws` draws are made; while twice the Monte Carlo standard error of
the minimum zone's estimate, u or either interval end (coverage_interval) exceeds
`mc_rel_tol` x u, the number of draws is doubled (continuing the same seeded stream, so the
result is still a function of the inputs and the seed), up to `max_draws`. The figures and the
standard errors reported are those of all the draws made (`draws` in the result); the decision
rule widens the interval ends by 2 standard errors, so a run stopped at the cap, or made with
`adaptive = false`, errs towards NOT PROVEN rather than PASS.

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
from ivmp_core.flatness.coverage_interval import (  # noqa: F401 (re-exported)
    BIAS_SCALE,
    U_BIAS_FRACTION,
    FigureUncertainty,
    Method,
    summarise,
)
from ivmp_core.flatness.minimum_zone import minimum_zone
from ivmp_core.flatness.plane_fit import FloatArray, fit_plane
from ivmp_core.params import Params

Source = Literal["covariance", "sigmas"]
# Draws are generated and evaluated in blocks of this many, to bound memory at large n.
_BLOCK = 256
# Blocks drawn and evaluated together in one round (memory: _ROUND x _BLOCK x 3n floats).
_ROUND = 8
_METHODS: tuple[Method, Method] = ("exact", "lsq")


class UncertaintyParams(Params):
    """Monte Carlo settings (TOML section `flatness.uncertainty`)."""

    enabled: bool = Field(default=True, description="compute the uncertainty when sigmas exist")
    draws: int = Field(default=1000, ge=50, le=200_000, description="Monte Carlo trials M")
    seed: int = Field(default=0, ge=0, le=2**32 - 1, description="random seed of the draws")
    adaptive: bool = Field(
        default=True,
        description="GUM S1 7.9: double the draws until the figures are stable (mc_rel_tol)",
    )
    max_draws: int = Field(
        default=16_000, ge=50, le=1_000_000, description="cap of the adaptive draws (>= draws)"
    )
    mc_rel_tol: float = Field(
        default=0.2,
        gt=0.0,
        le=1.0,
        description="stable: 2 MC standard errors of estimate, u and interval ends <= this x u",
    )
    psd_rel_tol: float = Field(
        default=1e-9,
        gt=0.0,
        le=1e-3,
        description="eigenvalues >= -psd_rel_tol * largest are round-off, not an error",
    )

    def most_draws(self) -> int:
        """The most draws a run may make (the adaptive cap, or exactly `draws`)."""
        return max(self.draws, self.max_draws) if self.adaptive else self.draws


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
class FlatnessUncertainty:
    """All figures' Monte Carlo results, with what they came from."""

    figures: tuple[FigureUncertainty, ...]
    source: Source
    draws: int
    seed: int
    rank: int
    min_eigenvalue_mm2: float
    # Why the draws stopped: "stable" (adaptive, GUM S1 7.9), "cap" (max_draws reached before
    # stability: the standard errors say how far from it), "fixed" (adaptive off).
    stop: str = "fixed"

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
            # The measurand's estimate and its interval as estimate - U-, estimate + U+.
            out[f"{prefix}_estimate_mm"] = f.corrected_mm
            out[f"{prefix}_expanded_mm"] = list(f.expanded_mm)
            out[f"{prefix}_noise_dominated"] = f.noise_dominated
            # None: too few draws for a standard error (JSON has no infinity).
            out[f"{prefix}_mc_se_mm"] = {
                k: (v if np.isfinite(v) else None)
                for k, v in (
                    ("estimate", f.se_corrected_mm),
                    ("u", f.se_u_mm),
                    ("ci95_low", f.se_low_mm),
                    ("ci95_high", f.se_high_mm),
                )
            }
            out[f"{prefix}_draws"] = f.draws
        return out

    def describe(self) -> dict[str, Any]:
        return {
            "method": "Monte Carlo (GUM Supplement 1), noise bias corrected (see flatness.uncertainty)",
            "source": self.source,
            "draws": self.draws,
            "draws_stopped": self.stop,
            "seed": self.seed,
            "covariance_rank": self.rank,
            "min_eigenvalue_mm2": self.min_eigenvalue_mm2,
        }


def covariance_factor(
    cov_mm2: ArrayLike, psd_rel_tol: float = 1e-9
) -> tuple[FloatArray, float, int]:
    """L (m, m) with L L^T = cov over its positive eigen-directions, the smallest eigenvalue,
    and the rank r (the number of those directions).

    L is the symmetric square root V sqrt(lambda) V^T over the kept eigenvectors V, not
    V sqrt(lambda): eigenvectors of near-equal eigenvalues rotate freely under round-off (BLAS
    threads, another machine), V sqrt(lambda) with them, and so would the draws of a seeded
    Monte Carlo (0.5-0.8 % of u on a designed network); the symmetric root is unique, so the
    draws move only by the round-off.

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
    kept = vec[:, keep]
    return (kept * np.sqrt(lam[keep])) @ kept.T, lam_min, int(keep.sum())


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


def draw_deltas(
    rng: np.random.Generator, m: int, factor: FloatArray | None, scale: FloatArray | None
) -> FloatArray:
    """(m, 3n) coordinate errors of m draws: z @ L^T for a covariance factor L (3n, 3n), else
    z * sigmas (3n,) for independent sigmas; z standard normal from `rng`, in order. The one
    place where draws are made (a sparse covariance would change only this)."""
    if factor is not None:
        return rng.standard_normal((m, factor.shape[1])) @ factor.T
    assert scale is not None
    return rng.standard_normal((m, len(scale))) * scale


def _stable(f: FigureUncertainty, rel_tol: float) -> bool:
    """GUM S1 7.9.4: 2 standard errors of every reported value within the numerical tolerance."""
    return 2.0 * f.max_se_mm() <= rel_tol * f.u_mm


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
        params: draws (the first round; adaptive: doubled until stable or max_draws), seed,
            PSD tolerance.
        covariance_mm2: (3n, 3n) covariance, mm^2, coordinates ordered x0, y0, z0, x1, ...,
            or a `PointSampler` of the n points (a large network's factored covariance).
        sigmas_mm: (n, 3) independent 1-sigma of x, y, z, mm (used when no covariance).
        panel: optional (n,) panel labels; each panel's figures are propagated too.
        progress: called as progress(done, cap) after each block of draws (cap: the most
            draws the adaptive scheme may make).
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
        factor, lam_min, rank = covariance_factor(cov, params.psd_rel_tol)
        source = "covariance"
    else:
        assert sigmas_mm is not None
        scale = _sigmas_factor(sigmas_mm, n)
        rank, lam_min, source = int((scale > 0).sum()), float((scale**2).min()), "sigmas"
    scopes: dict[str, NDArray[np.intp] | None] = {"all": None, **_panel_members(panel, n)}
    values = {s: _figures(points if idx is None else points[idx]) for s, idx in scopes.items()}
    rng = np.random.default_rng(params.seed)
    evaluate = functools.partial(_block_figures, points, scopes)
    cap = params.most_draws()
    chunks: dict[str, list[FloatArray]] = {s: [] for s in scopes}
    done, target = 0, params.draws
    while True:
        # The draws come from one generator in order, so the blocks are the same wherever they
        # are evaluated; `map_blocks` (e.g. a process pool's map) only decides where. At most
        # _ROUND blocks exist at once, to bound memory at large n.
        while done < target:
            sizes = [min(_BLOCK, target - s) for s in range(done, target, _BLOCK)][:_ROUND]
            blocks = [
                sampler.draw(rng, m).reshape(m, 3 * n)
                if sampler is not None
                else draw_deltas(rng, m, factor, scale)
                for m in sizes
            ]
            for figures_of_block in map_blocks(evaluate, blocks):
                for s in scopes:
                    chunks[s].append(figures_of_block[s])
                done += len(figures_of_block["all"])
                if progress is not None:
                    progress(done, cap)
        out = {s: np.concatenate(chunks[s]) for s in scopes}
        figures = tuple(
            summarise(s, method, values[s][col], out[s][:, col])
            for s in scopes
            for col, method in enumerate(_METHODS)
        )
        # The verdict rests on the minimum zone: its figures decide when the draws suffice.
        exact = [f for f in figures if f.method == "exact"]
        if not params.adaptive:
            stop = "fixed"
            break
        if all(_stable(f, params.mc_rel_tol) for f in exact):
            stop = "stable"
            break
        if done >= cap:
            stop = "cap"
            break
        target = min(cap, 2 * target)
    return FlatnessUncertainty(
        figures=figures,
        source=source,  # type: ignore[arg-type]
        draws=done,
        stop=stop,
        seed=params.seed,
        rank=int(rank),
        min_eigenvalue_mm2=lam_min,
    )
