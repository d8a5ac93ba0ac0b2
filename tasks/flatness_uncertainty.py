"""The flatness stage's Monte Carlo uncertainty: choosing its source, its table and JSON keys.

Prefect-free (unlike `tasks.stages.flatness`) so that `ivmp flatness POINTS` reports the uncertainty of
a point file with sx_mm, sy_mm, sz_mm columns without importing the orchestration.
Source, in order: the adjust stage's covariance (factored, or the dense table of older runs:
`covariance_table.read_points_covariance`), else the sigma
columns when every point has all three, else none (a file without sigmas has no uncertainty).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.flatness.conformance import (
    RULE_TEXT,
    Conformance,
    DecisionRule,
    decide_conformance,
)
from ivmp_core.flatness.evaluation import FlatnessParams, FlatnessResult
from ivmp_core.flatness.uncertainty import FlatnessUncertainty, flatness_uncertainty
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from tasks.parallel import compute_pool
from tasks.storage.covariance_table import covariance_from_table
from tasks.storage.schemas import FLATNESS_UNCERTAINTY

_SIGMAS = ["sx_mm", "sy_mm", "sz_mm"]


def adaptive_note(params: FlatnessParams) -> str:
    """Shown beside the draw count: with adaptive draws the total is a cap, not a target."""
    return "(up to; stops when the interval is stable)" if params.uncertainty.adaptive else ""


def point_sigmas(points: pd.DataFrame) -> np.ndarray | None:
    """(n, 3) sx, sy, sz when every point has all three; None when none has any."""
    s = points[_SIGMAS].to_numpy(dtype=np.float64)
    known = np.isfinite(s)
    if not known.any():
        return None
    if not known.all():
        row, col = (int(v) for v in np.argwhere(~known)[0])
        raise InputError(
            f"point {points['target_id'].iloc[row]!r}: {_SIGMAS[col]} missing while other "
            f"sigmas are given; give sx_mm, sy_mm, sz_mm for every point or for none"
        )
    return s


def points_uncertainty(
    points: pd.DataFrame,
    params: FlatnessParams,
    covariance: pd.DataFrame | FactoredCovariance | np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> FlatnessUncertainty | None:
    """Monte Carlo uncertainty from the covariance, else the sigma columns, else None.

    ``covariance``: the dense long table (`covariance_table.covariance_to_table`), or what
    `covariance_table.read_points_covariance` returns for the points' target IDs.

    `progress(done, total)` is called after each block of draws (the stage shows it)."""
    if not params.uncertainty.enabled:
        return None
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=np.float64)
    panel = points["panel"].to_numpy() if points["panel"].notna().any() else None
    # The draws' blocks go to the compute pool's workers when it is enabled (same figures).
    common: dict[str, Any] = {
        "panel": panel,
        "progress": progress,
        "map_blocks": compute_pool.map_in_order,
    }
    if covariance is not None:
        cov = (
            covariance_from_table(covariance, points["target_id"].astype(str).tolist())
            if isinstance(covariance, pd.DataFrame)
            else covariance
        )
        return flatness_uncertainty(xyz, params.uncertainty, covariance_mm2=cov, **common)
    sigmas = point_sigmas(points)
    if sigmas is None:
        return None
    return flatness_uncertainty(xyz, params.uncertainty, sigmas_mm=sigmas, **common)


def uncertainty_table(unc: FlatnessUncertainty | None) -> pd.DataFrame:
    rows = (
        []
        if unc is None
        else [
            {
                "scope": f.scope,
                "method": f.method,
                "flatness_mm": f.value_mm,
                "u_mm": f.u_mm,
                "u_mc_mm": f.u_mc_mm,
                "u_bias_mm": f.u_bias_mm,
                "mc_mean_mm": f.mc_mean_mm,
                "mc_bias_mm": f.mc_bias_mm,
                "bias_mm": f.bias_mm,
                "corrected_mm": f.corrected_mm,
                "ci95_low_mm": f.ci95_mm[0],
                "ci95_high_mm": f.ci95_mm[1],
                "mc_low_mm": f.mc_interval_mm[0],
                "mc_high_mm": f.mc_interval_mm[1],
                "draws": f.draws,
                "source": unc.source,
                "noise_dominated": f.noise_dominated,
                "se_corrected_mm": f.se_corrected_mm,
                "se_u_mm": f.se_u_mm,
                "se_low_mm": f.se_low_mm,
                "se_high_mm": f.se_high_mm,
            }
            for f in unc.figures
        ]
    )
    return pd.DataFrame(rows, columns=FLATNESS_UNCERTAINTY.column_names)


def no_uncertainty_reason(params: FlatnessParams, adjusted: bool, has_covariance: bool) -> str:
    """Why a run has no uncertainty (shown in the summary, the verdict and the report)."""
    if not params.uncertainty.enabled:
        return "flatness.uncertainty.enabled = false"
    if adjusted and not has_covariance:
        return "the adjustment computed no covariance (adjust.compute_covariance = false)"
    return "the points carry no covariance or sigmas"


def summary_with_uncertainty(
    result: FlatnessResult, unc: FlatnessUncertainty | None, no_uncertainty: str | None = None
) -> dict[str, Any]:
    """The stage's (and the CLI's) JSON object: FlatnessResult.to_summary + contract 10 keys;
    without an uncertainty, `flatness_no_uncertainty_reason` says why (`no_uncertainty`)."""
    summary = result.to_summary()
    if unc is None:
        summary["uncertainty"] = "none"
        summary["flatness_no_uncertainty_reason"] = (
            no_uncertainty or "the points carry no covariance or sigmas"
        )
        return summary
    summary.update(unc.summary_keys("all"))
    summary["uncertainty"] = unc.describe()
    for label, sub in (summary.get("per_panel") or {}).items():
        sub.update(unc.summary_keys(label))
    return summary


def summary_conformance(
    summary: dict[str, Any], tolerance_mm: float, rule: DecisionRule = "iso14253-1"
) -> Conformance:
    """The verdict on a flatness summary (the stage's summary.json or the CLI's object).

    The estimate is the bias-corrected flatness when an uncertainty exists (the raw minimum
    zone otherwise); the interval and its Monte Carlo standard errors are the summary's."""
    ci = summary.get("flatness_ci95_mm")
    # A standard error given as None is unknown (too few draws): infinite, so never a PASS.
    se = {
        k: (float("inf") if v is None else v)
        for k, v in (summary.get("flatness_mc_se_mm") or {}).items()
    }
    return decide_conformance(
        tolerance_mm,
        summary.get("flatness_estimate_mm", summary["flatness_mm"]),
        None if ci is None else (float(ci[0]), float(ci[1])),
        (float(se.get("ci95_low", 0.0)), float(se.get("ci95_high", 0.0))),
        rule,
        summary.get(
            "flatness_no_uncertainty_reason",
            "its uncertainty was not evaluated (the points carry no covariance or sigmas)",
        ),
    )


def verdict_keys(
    summary: dict[str, Any], tolerance_mm: float | None, rule: DecisionRule = "iso14253-1"
) -> dict[str, Any]:
    """JSON keys of the decision (contract 16): verdict, decision_rule and why; {} without T."""
    if tolerance_mm is None:
        return {}
    c = summary_conformance(summary, tolerance_mm, rule)
    return {
        "tolerance_mm": tolerance_mm,
        "verdict": c.verdict,
        "decision_rule": c.decision_rule,
        "decision_rule_text": RULE_TEXT[c.decision_rule],
        "verdict_reason": c.reason,
    }
