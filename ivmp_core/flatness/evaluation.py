"""Flatness of a measured point set: the public entry point of the flatness stage.

`evaluate_flatness` returns the exact minimum zone (ISO 12781 / ISO 1101: the smallest distance
between two parallel planes enclosing all points) as the primary figure, with the least-squares
peak-to-valley and the paper's DE-PSO beside it, a Chebyshev-LP cross-check of the exact value,
per-point signed deviations from the minimum-zone mid plane and, for discontinuous surfaces
(points labelled by panel), each panel's own result.

`FlatnessParams.method` selects what is computed beside the exact zone, which is always computed
(it costs milliseconds, and every figure is reported relative to it):

    "lsq"     exact zone + LSQ plane
    "exact"   exact zone + LSQ plane + LP cross-check
    "de-pso"  exact zone + LSQ plane + DE-PSO
    "all"     everything
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.flatness.de_pso import DePsoParams, DePsoResult, de_pso
from ivmp_core.flatness.minimum_zone import MinimumZone, chebyshev_zone, minimum_zone
from ivmp_core.flatness.plane_fit import FloatArray, PlaneFit, fit_plane
from ivmp_core.flatness.uncertainty import UncertaintyParams
from ivmp_core.params import Params

__all__ = [
    "DePsoParams",
    "FlatnessParams",
    "FlatnessResult",
    "evaluate_flatness",
    "validate_points",
]

# Largest coordinate magnitude accepted, mm (1000 km): far beyond any panel, and it keeps every
# square in the plane fit finite - 1e200 mm made LAPACK's SVD spin for ever, 1e300 overflowed.
MAX_COORDINATE_MM = 1e9

# Relative sizes below which a point set has no plane: RMS extent against the coordinate
# magnitude (all points coincide) and second against first principal extent (collinear).
_COINCIDENT_REL = 1e-10
_COLLINEAR_REL = 1e-10


class FlatnessParams(Params):
    """Parameters of the flatness stage (TOML section `flatness`)."""

    method: Literal["exact", "de-pso", "lsq", "all"] = Field(
        default="all", description="what to compute beside the exact minimum zone"
    )
    de_pso: DePsoParams = DePsoParams()
    uncertainty: UncertaintyParams = UncertaintyParams()
    lp_tolerance_mm: float = Field(
        default=1e-9, gt=0.0, description="largest LP-vs-exact disagreement accepted"
    )


# Frozen, so one shared default instance is safe.
DEFAULT_FLATNESS = FlatnessParams()


@dataclass(frozen=True)
class FlatnessResult:
    """Flatness of one point set (or one panel of it). Frames: the input frame of the points.

    Attributes:
        n_points: number of points evaluated.
        flatness_mm: exact minimum-zone flatness, mm (== max_dev_mm - min_dev_mm).
        lsq_flatness_mm: peak-to-valley about the least-squares plane, mm.
        de_pso_flatness_mm: DE-PSO's flatness, mm; None unless method is "de-pso" or "all".
        normal: (3,) float64 unit normal of the minimum-zone planes, oriented to the LSQ
            normal's side (which is in the +z hemisphere; see plane_fit.orient_normal).
        offset_mm: position of the minimum-zone mid plane: normal . p == offset_mm on it, mm.
        deviations_mm: (n,) float64, mm: signed distance of each point to the mid plane, positive
            along `normal`, in input order.
        max_dev_mm, min_dev_mm, rms_mm: of `deviations_mm`.
        lsq_normal: (3,) float64 unit normal of the LSQ plane (+z hemisphere).
        lsq_deviations_mm: (n,) float64, mm: signed distances to the LSQ plane, input order.
        contact_indices: certificate points, upper-plane ones first, then lower-plane ones;
            input indices (of the whole input also for per-panel results).
        contact_upper, contact_lower: the same, split by plane.
        contact_kind: "facet-vertex" (3 + 1), "edge-edge" (2 + 2) or "coplanar".
        n_hull_vertices: convex-hull vertices the exact search and DE-PSO ran on.
        lp_flatness_mm, lp_disagreement_mm, lp_agrees: Chebyshev-LP cross-check (None unless
            method is "exact" or "all"); lp_agrees is disagreement <= params.lp_tolerance_mm.
        de_pso_normal, de_pso_history, de_pso_iterations, de_pso_seconds, de_pso_evaluations:
            DE-PSO's normal, best flatness after each generation ((iterations,) float64, mm),
            generations run, wall time and fitness evaluations (None when DE-PSO did not run).
        exact_seconds, lp_seconds: wall time of the exact search (hull included) and of the LP.
        method: the method that produced this result.
        point_indices: (n,) intp input indices of the points of this result (per-panel results);
            None for the whole set (all points, in order).
        per_panel: each panel's own result, keyed by str(label); None without panel labels.
    """

    n_points: int
    flatness_mm: float
    lsq_flatness_mm: float
    de_pso_flatness_mm: float | None
    normal: FloatArray
    offset_mm: float
    deviations_mm: FloatArray
    max_dev_mm: float
    min_dev_mm: float
    rms_mm: float
    lsq_normal: FloatArray
    lsq_deviations_mm: FloatArray
    contact_indices: tuple[int, ...]
    contact_upper: tuple[int, ...]
    contact_lower: tuple[int, ...]
    contact_kind: str
    n_hull_vertices: int
    lp_flatness_mm: float | None
    lp_disagreement_mm: float | None
    lp_agrees: bool | None
    de_pso_normal: FloatArray | None
    de_pso_history: FloatArray | None
    de_pso_iterations: int | None
    de_pso_seconds: float | None
    de_pso_evaluations: int | None
    exact_seconds: float
    lp_seconds: float | None
    method: str
    point_indices: NDArray[np.intp] | None = None
    per_panel: dict[str, FlatnessResult] | None = None

    @property
    def de_pso_gap_mm(self) -> float | None:
        """DE-PSO flatness minus the exact one, mm (>= 0 up to rounding); None without DE-PSO."""
        if self.de_pso_flatness_mm is None:
            return None
        return self.de_pso_flatness_mm - self.flatness_mm

    def to_summary(self) -> dict[str, Any]:
        """Plain JSON-able numbers (floats, ints, bools, None, lists; no arrays)."""

        def opt(x: float | None) -> float | None:
            return None if x is None else float(x)

        return {
            "n_points": int(self.n_points),
            "flatness_mm": float(self.flatness_mm),
            "lsq_flatness_mm": float(self.lsq_flatness_mm),
            "de_pso_flatness_mm": opt(self.de_pso_flatness_mm),
            "de_pso_gap_mm": opt(self.de_pso_gap_mm),
            "normal": [float(v) for v in self.normal],
            "offset_mm": float(self.offset_mm),
            "max_dev_mm": float(self.max_dev_mm),
            "min_dev_mm": float(self.min_dev_mm),
            "rms_mm": float(self.rms_mm),
            "lsq_normal": [float(v) for v in self.lsq_normal],
            "lp_flatness_mm": opt(self.lp_flatness_mm),
            "lp_disagreement_mm": opt(self.lp_disagreement_mm),
            "lp_agrees": None if self.lp_agrees is None else bool(self.lp_agrees),
            "contact_kind": self.contact_kind,
            "contact_upper": [int(i) for i in self.contact_upper],
            "contact_lower": [int(i) for i in self.contact_lower],
            "n_hull_vertices": int(self.n_hull_vertices),
            "de_pso_iterations": None
            if self.de_pso_iterations is None
            else int(self.de_pso_iterations),
            "de_pso_evaluations": None
            if self.de_pso_evaluations is None
            else int(self.de_pso_evaluations),
            "de_pso_seconds": opt(self.de_pso_seconds),
            "exact_seconds": float(self.exact_seconds),
            "lp_seconds": opt(self.lp_seconds),
            "method": self.method,
            "per_panel": None
            if self.per_panel is None
            else {name: r.to_summary() for name, r in self.per_panel.items()},
        }


def _validated(points_mm: ArrayLike, what: str = "points") -> tuple[FloatArray, PlaneFit]:
    """Check a point set and fit its LSQ plane (the fit's spectrum decides degeneracy)."""
    try:
        p = np.array(points_mm, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what} must be numeric (n, 3) coordinates in mm: {exc}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{what} must have shape (n, 3); got {p.shape}")
    if not np.isfinite(p).all():
        finite = np.isfinite(p).all(axis=1)
        row = int(np.flatnonzero(~finite)[0])
        raise InputError(
            f"{what}: row {row + 1} is not finite ({', '.join(repr(float(v)) for v in p[row])}); "
            f"{int((~finite).sum())} non-finite row(s) in total (rows counted from 1)"
        )
    if (big := np.abs(p) > MAX_COORDINATE_MM).any():
        row = int(np.flatnonzero(big.any(axis=1))[0])
        raise InputError(
            f"{what}: row {row + 1} has a coordinate beyond +-{MAX_COORDINATE_MM:.0e} mm "
            f"({', '.join(repr(float(v)) for v in p[row])}; rows counted from 1)"
        )
    if len(p) < 4:
        raise InputError(f"{what}: flatness needs at least 4 points; got {len(p)}")
    fit = fit_plane(p)
    s = fit.singular_values_mm
    magnitude = max(1.0, float(p.max()), -float(p.min()))
    if s[0] <= _COINCIDENT_REL * magnitude:
        raise InputError(f"{what}: all {len(p)} points coincide; no plane is defined")
    if s[1] <= _COLLINEAR_REL * s[0]:
        raise InputError(f"{what}: all {len(p)} points are collinear; no plane is defined")
    return p, fit


def validate_points(points_mm: ArrayLike) -> FloatArray:
    """Check a point set for flatness evaluation.

    Exactly coplanar sets are valid (flatness 0). Raises InputError, with a one-line message, on:
    non-numeric input, a shape other than (n, 3), a non-finite coordinate or one beyond
    +-MAX_COORDINATE_MM (the first such row is named, counted from 1), fewer than 4 points,
    all points coincident, all points collinear.

    Args:
        points_mm: (n, 3) array-like of x, y, z in mm.
    Returns:
        (n, 3) float64 copy of the points, mm.
    """
    return _validated(points_mm)[0]


def _evaluate_one(
    points: FloatArray, fit: PlaneFit, params: FlatnessParams, indices: NDArray[np.intp] | None
) -> FlatnessResult:
    t0 = time.perf_counter()
    zone: MinimumZone = minimum_zone(points, fit)
    exact_seconds = time.perf_counter() - t0

    # Deviations from the plane-frame coordinates: at 1e4 mm offsets, p . n would lose ~1e-12 mm.
    centred_proj = fit.local_mm @ (fit.plane_from_input @ zone.normal)
    mid_centred = 0.5 * (float(centred_proj.max()) + float(centred_proj.min()))
    deviations = centred_proj - mid_centred
    offset = mid_centred + float(fit.centroid_mm @ zone.normal)

    hull_points = points[zone.hull_vertices]
    lp_w = lp_dis = lp_secs = None
    lp_ok = None
    if params.method in ("exact", "all"):
        t1 = time.perf_counter()
        lp = chebyshev_zone(hull_points, fit.normal)
        lp_secs = time.perf_counter() - t1
        lp_proj = fit.local_mm @ (fit.plane_from_input @ lp.normal)
        lp_w = float(lp_proj.max() - lp_proj.min())
        lp_dis = abs(lp_w - float(np.ptp(deviations)))
        lp_ok = lp_dis <= params.lp_tolerance_mm

    dp: DePsoResult | None = None
    if params.method in ("de-pso", "all"):
        dp = de_pso(hull_points if params.de_pso.on_hull else points, params.de_pso, fit)

    def to_input(local: tuple[int, ...]) -> tuple[int, ...]:
        return local if indices is None else tuple(int(indices[i]) for i in local)

    upper, lower = to_input(zone.contact_upper), to_input(zone.contact_lower)
    return FlatnessResult(
        n_points=len(points),
        flatness_mm=float(deviations.max() - deviations.min()),
        lsq_flatness_mm=fit.flatness_mm,
        de_pso_flatness_mm=None if dp is None else dp.flatness_mm,
        normal=zone.normal,
        offset_mm=offset,
        deviations_mm=deviations,
        max_dev_mm=float(deviations.max()),
        min_dev_mm=float(deviations.min()),
        rms_mm=float(np.sqrt(np.mean(deviations**2))),
        lsq_normal=fit.normal,
        lsq_deviations_mm=fit.deviations_mm,
        contact_indices=upper + lower,
        contact_upper=upper,
        contact_lower=lower,
        contact_kind=zone.kind,
        n_hull_vertices=len(zone.hull_vertices),
        lp_flatness_mm=lp_w,
        lp_disagreement_mm=lp_dis,
        lp_agrees=lp_ok,
        de_pso_normal=None if dp is None else dp.normal,
        de_pso_history=None if dp is None else dp.history_mm,
        de_pso_iterations=None if dp is None else dp.iterations,
        de_pso_seconds=None if dp is None else dp.seconds,
        de_pso_evaluations=None if dp is None else dp.evaluations,
        exact_seconds=exact_seconds,
        lp_seconds=lp_secs,
        method=params.method,
        point_indices=indices,
    )


def evaluate_flatness(
    points_mm: ArrayLike,
    params: FlatnessParams = DEFAULT_FLATNESS,
    panel: ArrayLike | None = None,
) -> FlatnessResult:
    """Flatness of a point set, and of each panel of it when points carry panel labels.

    Args:
        points_mm: (n, 3) array-like of x, y, z in mm, any frame and orientation.
        params: what to compute and the DE-PSO settings.
        panel: optional (n,) labels (ints or strings); each panel needs at least 4 points and
            is evaluated on its own, the whole set as well.
    Returns:
        FlatnessResult of the whole set, with `per_panel` filled when `panel` is given.
    Raises:
        InputError: bad points (see validate_points) or bad panel labels, naming the panel.
    """
    points, fit = _validated(points_mm)
    result = _evaluate_one(points, fit, params, None)
    if panel is None:
        return result
    labels = np.asarray(panel)
    if labels.ndim != 1 or len(labels) != len(points):
        raise InputError(
            f"panel labels must have shape ({len(points)},) like the points; got {labels.shape}"
        )
    try:
        names, inverse = np.unique(labels, return_inverse=True)
    except TypeError:
        raise InputError("panel labels must be all numbers or all strings") from None
    if names.dtype.kind == "f" and np.isnan(names).any():
        raise InputError("panel labels contain NaN")
    per_panel: dict[str, FlatnessResult] = {}
    for k, name in enumerate(names):
        key = str(name.item() if hasattr(name, "item") else name)
        members = np.flatnonzero(inverse == k)
        sub, sub_fit = _validated(points[members], what=f"panel {key!r}")
        per_panel[key] = _evaluate_one(sub, sub_fit, params, members)
    return replace(result, per_panel=per_panel)
