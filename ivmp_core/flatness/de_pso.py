"""DE-PSO flatness search, as in the paper (§3.3, Eqs. 8-18).

A particle is the normal (A, B, C) of the reference plane (Eq. 8); its fitness is the flatness
error Delta = max d_i - min d_i (Eqs. 9, 10, 12). One generation:

* mutation (Eq. 17, "current-rand/1", the paper's Step 4): v_i = x_i + F (x_g - x_delta), with
  g, delta distinct and != i; Eq. 13's "rand/1" (x_delta + F (x_g - x_rho)) is selectable;
* PSO velocity (Eq. 11): u_i = w u_i + c1 r1 (pbest_i - x_i) + c2 r2 (gbest - x_i), r1, r2 ~
  U[0, 1] per dimension, added to the mutant (Eq. 18): v_i <- v_i + u_i;
* binomial crossover (Eq. 14) with probability CR and a forced dimension j_rand;
* greedy one-to-one selection (Eq. 15): the trial replaces x_i when f(trial) <= f(x_i).

Three things the paper leaves open are fixed here:

* the search runs in the LSQ plane frame, where the optimum normal is within about
  2 (LSQ peak-to-valley) / (in-plane width) rad of (0, 0, 1); Eq. 16's initial box is that cone
  around (0, 0, 1) (C in [1 - s, 1 + s]);
* every trial normal is renormalised to unit length and to the +z hemisphere before selection
  (`renormalise`): Delta is invariant under scaling and sign of (A, B, C), and without it the
  population also wanders along that redundant direction;
* the velocity constants are damped (w = 0.3, c1 = c2 = 0.5 by default).

Measured by bench/flatness.py on 10 deformed 10 m x 2.5 m panels (+-1 mm, 191 points) x 3
seeds: the defaults end within 1e-11 mm of the exact zone after a median of ~110 generations;
textbook w = 0.7, c1 = c2 = 1.5 miss by up to 2.6e-6 mm after the full 1000 generations, and by
up to 1.5e-4 mm without renormalisation; pure DE (w = c1 = c2 = 0) gets there but needs all
1000 generations. The PSO term is what makes the population contract quickly.

Note that with greedy selection a particle never moves to a worse place, so pbest_i == x_i and
the c1 term of Eq. 11 is identically zero; it is kept for fidelity to the paper.

Convergence (Step 6): the run stops when the fitness spread of the population falls below
`tolerance_mm`, or after `generations`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from ivmp_core.flatness.plane_fit import (
    FloatArray,
    PlaneFit,
    fit_plane,
    orient_normal,
    to_plane_frame,
)
from ivmp_core.params import Params


class DePsoParams(Params):
    """Parameters of the DE-PSO flatness search (TOML section `flatness.de_pso`)."""

    population: int = Field(default=30, ge=4, le=100_000, description="particles (the paper's E)")
    generations: int = Field(
        default=1000, ge=1, le=1_000_000, description="maximum generations (t_max)"
    )
    F: float = Field(default=0.5, gt=0.0, le=2.0, description="mutation scale factor")
    CR: float = Field(default=0.9, ge=0.0, le=1.0, description="crossover probability (C_g)")
    w: float = Field(default=0.3, ge=0.0, le=2.0, description="PSO inertia weight")
    c1: float = Field(default=0.5, ge=0.0, le=4.0, description="PSO cognitive factor")
    c2: float = Field(default=0.5, ge=0.0, le=4.0, description="PSO social factor")
    seed: int = Field(default=0, ge=0, le=2**63 - 1, description="seed of the random generator")
    tolerance_mm: float = Field(
        default=1e-10,
        ge=0.0,
        le=1e3,
        description="stop when the population's fitness spread is below",
    )
    mutation: Literal["current-rand/1", "rand/1"] = Field(
        default="current-rand/1", description="Eq. 17 (paper's Step 4) or Eq. 13"
    )
    renormalise: bool = Field(default=True, description="unit, +z normal after each trial")
    init_halfwidth: float | None = Field(
        default=None,
        gt=0.0,
        le=10.0,  # a box over unit-normal components: beyond 1 it already holds every direction
        description="half-width of the initial box of (A, B) in the LSQ frame; None: from the LSQ bound",
    )
    on_hull: bool = Field(
        default=True,
        description="evaluate on convex-hull vertices (same optimum, far fewer points)",
    )


# Frozen, so one shared default instance is safe.
DEFAULT_DE_PSO = DePsoParams()


@dataclass(frozen=True)
class DePsoResult:
    """Outcome of a DE-PSO run.

    Attributes:
        flatness_mm: best flatness error found, mm.
        normal: (3,) float64 unit normal of the best plane, input frame, oriented to the LSQ
            normal's side.
        history_mm: (iterations,) float64, mm: best flatness after each generation.
        iterations: generations run (<= params.generations).
        evaluations: fitness evaluations (particles x generations, plus the initial population).
        seconds: wall time of the search itself.
    """

    flatness_mm: float
    normal: FloatArray
    history_mm: FloatArray
    iterations: int
    evaluations: int
    seconds: float


def flatness_error(normals: FloatArray, points_mm: FloatArray) -> FloatArray:
    """Eq. 12: max_i d_i - min_i d_i for each candidate normal (need not be unit).

    Args:
        normals: (m, 3) float64 plane normals (A, B, C), frame of `points_mm`.
        points_mm: (k, 3) float64, mm.
    Returns:
        (m,) float64, mm.
    """
    proj = normals @ points_mm.T
    return (proj.max(axis=1) - proj.min(axis=1)) / np.linalg.norm(normals, axis=1)


def _flatness_error_blocked(normals: FloatArray, points_mm: FloatArray) -> FloatArray:
    # Over 1e6 points a (population x n) projection block would take hundreds of MB.
    step = max(1, 4_000_000 // max(1, len(normals)))
    hi = np.full(len(normals), -np.inf)
    lo = np.full(len(normals), np.inf)
    for start in range(0, len(points_mm), step):
        proj = normals @ points_mm[start : start + step].T
        hi = np.maximum(hi, proj.max(axis=1))
        lo = np.minimum(lo, proj.min(axis=1))
    return (hi - lo) / np.linalg.norm(normals, axis=1)


def _distinct_others(rng: np.random.Generator, size: int, count: int) -> np.ndarray:
    """(size, count) indices, each row distinct and different from its own row index."""
    keys = rng.random((size, size))
    keys[np.arange(size), np.arange(size)] = np.inf
    return np.argsort(keys, axis=1)[:, :count]


def _unit_up(x: FloatArray) -> FloatArray:
    x = x / np.linalg.norm(x, axis=1)[:, None]
    return np.where(x[:, 2:3] < 0.0, -x, x)


def de_pso(
    points_mm: FloatArray,
    params: DePsoParams = DEFAULT_DE_PSO,
    fit: PlaneFit | None = None,
) -> DePsoResult:
    """Minimise the flatness error over plane normals with DE-PSO.

    Args:
        points_mm: (k, 3) float64, mm, input frame: the points to evaluate on (the hull vertices,
            or all points; the optimum is the same).
        params: DE-PSO parameters.
        fit: LSQ plane defining the search frame; fitted to `points_mm` when None. Pass the fit of
            all points when `points_mm` are hull vertices, so that both runs search the same frame.
    Returns:
        DePsoResult in the input frame.
    """
    t0 = time.perf_counter()
    pts = np.asarray(points_mm, dtype=np.float64)
    fit = fit_plane(pts) if fit is None else fit
    local = to_plane_frame(pts, fit)
    evaluate = (
        flatness_error if len(local) * params.population <= 4_000_000 else (_flatness_error_blocked)
    )
    rng = np.random.default_rng(params.seed)
    size = params.population

    if params.init_halfwidth is not None:
        half = params.init_halfwidth
    else:
        # Tilting by theta widens the zone by at least sin(theta) * (in-plane width) - Z, so any
        # normal better than the LSQ one lies within asin(2 Z / width) of it (Z = LSQ P-V).
        in_plane = float(min(np.ptp(local[:, 0]), np.ptp(local[:, 1])))
        half = float(min(1.0, 2.0 * fit.flatness_mm / max(in_plane, 1e-300)))
        half = max(half, 1e-12)
    low = np.array([-half, -half, 1.0 - half])
    high = np.array([half, half, 1.0 + half])
    x = low + rng.random((size, 3)) * (high - low)  # Eq. 16
    if params.renormalise:
        x = _unit_up(x)
    fx = evaluate(x, local)
    velocity = np.zeros_like(x)
    pbest, f_pbest = x.copy(), fx.copy()
    history = np.empty(params.generations)
    evaluations = size
    iterations = 0
    for gen in range(params.generations):
        g = int(np.argmin(f_pbest))
        gbest = pbest[g]
        if params.mutation == "current-rand/1":
            r = _distinct_others(rng, size, 2)
            mutant = x + params.F * (x[r[:, 0]] - x[r[:, 1]])  # Eq. 17
        else:
            r = _distinct_others(rng, size, 3)
            mutant = x[r[:, 0]] + params.F * (x[r[:, 1]] - x[r[:, 2]])  # Eq. 13
        r1, r2 = rng.random((size, 3)), rng.random((size, 3))
        velocity = (
            params.w * velocity + params.c1 * r1 * (pbest - x) + params.c2 * r2 * (gbest - x)
        )  # Eq. 11
        mutant = mutant + velocity  # Eq. 18
        cross = rng.random((size, 3)) <= params.CR
        cross[np.arange(size), rng.integers(0, 3, size)] = True
        trial = np.where(cross, mutant, x)  # Eq. 14
        if params.renormalise:
            trial = _unit_up(trial)
        f_trial = evaluate(trial, local)
        evaluations += size
        better = f_trial <= fx  # Eq. 15
        x = np.where(better[:, None], trial, x)
        fx = np.where(better, f_trial, fx)
        improved = fx < f_pbest
        pbest[improved], f_pbest[improved] = x[improved], fx[improved]
        history[gen] = f_pbest.min()
        iterations = gen + 1
        if float(fx.max() - fx.min()) <= params.tolerance_mm:
            break
    best = int(np.argmin(f_pbest))
    n_local = pbest[best] / np.linalg.norm(pbest[best])
    normal = orient_normal(fit.plane_from_input.T @ n_local, fit.normal)
    return DePsoResult(
        flatness_mm=float(f_pbest[best]),
        normal=normal,
        history_mm=history[:iterations].copy(),
        iterations=iterations,
        evaluations=evaluations,
        seconds=time.perf_counter() - t0,
    )
