"""Comparing measurements of one panel: repeatability across inspections, and against a reference.

The paper's experiments (section 4-5, Tables 2-4): the same panel inspected several times, and
inspected by another instrument (laser tracker, theodolite, CMM). Coordinates of different
inspections live in slightly different datums, so every comparison first aligns by a best-fit
rigid transform (no scale: a scale error is a measurement error that must show) on common
targets, or by a similarity where a run's scale is unknown (no scale bar, no known distance:
its size is a nominal baseline's, and only its shape can be compared); flatness itself is compared as computed, since it is datum-invariant.

Target correspondence: IDs that do not start with 'u' (coded targets, a reference's own IDs,
point-file IDs) are stable and matched by ID. Uncoded labels ('u0001', ...) are assigned per
reconstruction and may differ between runs, so they are matched by position: after the rigid
fit on the ID-matched targets, each uncoded target pairs with the nearest unmatched target of
the other set when they are mutual nearest neighbours within `tolerance_mm`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ivmp_core.errors import InputError
from ivmp_core.flatness.plane_fit import FloatArray

MIN_COMMON = 4
UNCODED_PREFIX = "u"


@dataclass(frozen=True)
class RigidFit:
    """target ~= scale * R @ source + t_mm, least squares over the pairs (Kabsch, no
    reflection; Umeyama when the scale is fitted too).

    Attributes:
        R: (3, 3) rotation; t_mm: (3,) translation, mm (the target's unit).
        residuals_mm: (n, 3) target - (scale R source + t), in the target's unit and frame.
        rmse_mm: (3,) per-axis RMS of the residuals, the target's unit.
        scale: target / source; 1 for a rigid fit.
    """

    R: FloatArray
    t_mm: FloatArray
    residuals_mm: FloatArray
    rmse_mm: FloatArray
    scale: float = 1.0

    def apply(self, points_mm: FloatArray) -> FloatArray:
        return self.scale * np.asarray(points_mm, dtype=np.float64) @ self.R.T + self.t_mm


def fit_rigid(source_mm: FloatArray, target_mm: FloatArray) -> RigidFit:
    """Best-fit rigid transform mapping (n, 3) `source_mm` onto (n, 3) `target_mm`, n >= 3."""
    return _fit(source_mm, target_mm, with_scale=False)


def fit_similarity(source: FloatArray, target: FloatArray) -> RigidFit:
    """Best-fit similarity (7 parameters) mapping (n, 3) `source` onto (n, 3) `target`, n >= 3:
    for runs whose scale is unknown (no bar, no known distance), where only shape compares."""
    return _fit(source, target, with_scale=True)


def _fit(source_mm: FloatArray, target_mm: FloatArray, with_scale: bool) -> RigidFit:
    src = np.asarray(source_mm, dtype=np.float64)
    dst = np.asarray(target_mm, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InputError(f"rigid fit needs two (n, 3) sets, n >= 3; got {src.shape}, {dst.shape}")
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, sv, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    var = float(np.sum((src - cs) ** 2))
    scale = float((sv[0] + sv[1] + d * sv[2]) / var) if with_scale and var > 0 else 1.0
    t = cd - scale * rot @ cs
    res = dst - (scale * src @ rot.T + t)
    return RigidFit(
        R=rot, t_mm=t, residuals_mm=res, rmse_mm=np.sqrt(np.mean(res**2, axis=0)), scale=scale
    )


@dataclass(frozen=True)
class ShapeAgreement:
    """How two point sets of the same target IDs relate by the best similarity (Umeyama).

    Attributes:
        scale: target / source (0.001: the target is in metres where the source is in mm).
        median_residual: median distance after scaling, rotating and shifting the source, in the
            target's unit: sub-mm for two measurements of one panel in mm, tens of mm for two
            panels whose coded targets merely share IDs.
        relative_residual: median_residual / the target's RMS distance from its centroid: near 0
            for one shape (in any unit), order 1 for unrelated shapes.
    """

    scale: float
    median_residual: float
    relative_residual: float


def shape_agreement(source: FloatArray, target: FloatArray) -> ShapeAgreement:
    """The best similarity from (n, 3) `source` onto (n, 3) `target`, n >= 3."""
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    cs, cd = src - src.mean(axis=0), dst - dst.mean(axis=0)
    var_src, spread = float(np.sum(cs**2)), float(np.sqrt(np.mean(np.sum(cd**2, axis=1))))
    if not (var_src > 0.0 and spread > 0.0):
        return ShapeAgreement(float("nan"), float("nan"), float("nan"))
    u, sv, vt = np.linalg.svd(cs.T @ cd)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    scale = float((sv[0] + sv[1] + d * sv[2]) / var_src)
    median = float(np.median(np.linalg.norm(cd - scale * cs @ rot.T, axis=1)))
    return ShapeAgreement(scale, median, median / spread)


def unit_hint(scale: float) -> str:
    """What a similarity scale (target / source, target in mm) suggests about the target's unit."""
    for factor, unit in (
        (1e-3, "metres"),
        (1e-1, "centimetres"),
        (1 / 25.4, "inches"),
        (1e3, "micrometres"),
    ):
        if abs(np.log(scale / factor)) < 0.05:
            return f"it looks like {unit}"
    return "not a unit the coordinates could have been written in"


def _is_uncoded(ids: Sequence[str]) -> NDArray[np.bool_]:
    return np.array([str(i).startswith(UNCODED_PREFIX) for i in ids], dtype=bool)


def match_targets(
    ref_ids: Sequence[str],
    ref_mm: FloatArray,
    ids: Sequence[str],
    points_mm: FloatArray,
    tolerance_mm: float = 5.0,
    what: str = "comparison",
    similarity: bool = False,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index pairs (into ref, into points) of the same physical targets (rule in module doc;
    with ``similarity`` the fit on the ID-matched targets scales too).

    Raises InputError when fewer than MIN_COMMON targets match by ID.
    """
    ref_ids = [str(i) for i in ref_ids]
    ids = [str(i) for i in ids]
    pos = {t: k for k, t in enumerate(ids)}
    by_id = [(i, pos[t]) for i, t in enumerate(ref_ids) if not t.startswith("u") and t in pos]
    if len(by_id) < MIN_COMMON:
        raise InputError(
            f"{what}: {len(by_id)} targets in common by ID (coded), at least {MIN_COMMON} needed"
        )
    ri = np.array([a for a, _ in by_id], dtype=np.intp)
    pi = np.array([b for _, b in by_id], dtype=np.intp)
    ref_mm = np.asarray(ref_mm, dtype=np.float64)
    points_mm = np.asarray(points_mm, dtype=np.float64)
    fit = (fit_similarity if similarity else fit_rigid)(points_mm[pi], ref_mm[ri])
    free_ref = np.setdiff1d(np.arange(len(ref_ids)), ri)
    free_pts = np.flatnonzero(_is_uncoded(ids))
    if free_ref.size and free_pts.size:
        moved = fit.apply(points_mm[free_pts])
        d_pr, j_pr = cKDTree(ref_mm[free_ref]).query(moved)
        _, j_rp = cKDTree(moved).query(ref_mm[free_ref])
        mutual = (j_rp[j_pr] == np.arange(len(free_pts))) & (d_pr <= tolerance_mm)
        ri = np.concatenate([ri, free_ref[j_pr[mutual]]])
        pi = np.concatenate([pi, free_pts[mutual]])
    return ri, pi


@dataclass(frozen=True)
class Repeatability:
    """Spread of repeated inspections of one panel (paper Table 2).

    Attributes:
        target_ids: (m,) labels (the first run's) of the targets common to every run.
        aligned_mm: (runs, m, 3) coordinates of each run, aligned to their mean (rigidly, or
            by a similarity), in the first run's unit.
        per_target_std_mm: (m, 3) standard deviation over runs per target and axis, likewise.
        coord_std_mm: (3,) RMS over targets of per_target_std_mm, per axis, likewise.
        scales: (runs,) each run's scale onto the first run (1 for rigid alignment).
        rms_to_first_mm: (runs - 1, 3) per-axis RMS of each later run's aligned coordinates
            minus the first run's, the first run's unit.
    """

    target_ids: tuple[str, ...]
    aligned_mm: FloatArray
    per_target_std_mm: FloatArray
    coord_std_mm: FloatArray
    scales: FloatArray
    rms_to_first_mm: FloatArray


def repeatability(
    runs: Sequence[tuple[Sequence[str], FloatArray]],
    tolerance_mm: float = 5.0,
    similarity: bool = False,
) -> Repeatability:
    """Per-target coordinate spread of >= 2 runs, each (ids, (n, 3) points mm).

    Targets are matched to the first run (module doc), kept when every run has them; each run is
    aligned to the first, then all to their mean (one generalised-Procrustes refinement), by a
    rigid transform or, with ``similarity`` (runs of unknown scale), by a 7-parameter similarity
    whose scale is fixed on the first run's.
    """
    fit = fit_similarity if similarity else fit_rigid
    if len(runs) < 2:
        raise InputError("repeatability needs at least 2 runs")
    ids0, pts0 = [str(i) for i in runs[0][0]], np.asarray(runs[0][1], dtype=np.float64)
    maps = []
    for k, (ids, pts) in enumerate(runs[1:], start=1):
        ri, pi = match_targets(
            ids0, pts0, ids, pts, tolerance_mm, what=f"run {k + 1} vs run 1", similarity=similarity
        )
        maps.append(dict(zip(ri.tolist(), pi.tolist(), strict=True)))
    common = [i for i in range(len(ids0)) if all(i in m for m in maps)]
    if len(common) < MIN_COMMON:
        raise InputError(f"only {len(common)} targets common to all runs; {MIN_COMMON} needed")
    stack = [pts0[common]]
    for (_, pts), m in zip(runs[1:], maps, strict=True):
        stack.append(np.asarray(pts, dtype=np.float64)[[m[i] for i in common]])
    to_first = [fit(s, stack[0]) for s in stack[1:]]
    aligned = np.array([stack[0]] + [f.apply(s) for f, s in zip(to_first, stack[1:], strict=True)])
    mean = aligned.mean(axis=0)
    # The mean's scale is the first run's: align the mean's shape, not its size, once more.
    aligned = np.array([fit_rigid(s, mean).apply(s) for s in aligned])
    std = aligned.std(axis=0, ddof=1)
    diff = aligned[1:] - aligned[0]
    return Repeatability(
        target_ids=tuple(ids0[i] for i in common),
        aligned_mm=aligned,
        per_target_std_mm=std,
        coord_std_mm=np.sqrt(np.mean(std**2, axis=0)),
        scales=np.array([1.0] + [f.scale for f in to_first]),
        rms_to_first_mm=np.sqrt(np.mean(diff**2, axis=1)),
    )
