"""Stage `flatness`: minimum-zone, least-squares and DE-PSO flatness of the measured points.

Reads: `points3d.parquet` of the upstream `points` (import) or `adjust` stage, and the adjust
stage's covariance when it has one (`covariance_table.read_points_covariance`).
Writes: `deviations.parquet` (per point), `flatness_summary.parquet` (per scope and method),
`convergence.parquet` (DE-PSO history), `flatness_uncertainty.parquet` (Monte Carlo, per scope
and method: from the full covariance when the input has it, else from the sx/sy/sz columns when
every point has them, else no rows), `summary.json` (the CLI's JSON object, with
`flatness_u_mm`, `flatness_ci95_mm`, `flatness_bias_mm`, ... when an uncertainty was computed).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ivmp_core.flatness.evaluation import FlatnessParams, FlatnessResult, evaluate_flatness
from tasks.flatness_uncertainty import (
    adaptive_note,
    no_uncertainty_reason,
    points_uncertainty,
    summary_with_uncertainty,
    uncertainty_table,
)
from tasks.progress import Progress
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.covariance_table import read_points_covariance
from tasks.storage.schemas import (
    CONVERGENCE,
    DEVIATIONS,
    FLATNESS_SUMMARY,
    FLATNESS_UNCERTAINTY,
    POINTS3D,
)
from tasks.storage.stage_outputs import excluded_targets, points_input, surface_points
from tasks.storage.store import StageRef, StageWriter, Store

# 2: Monte Carlo uncertainty (flatness_uncertainty table, summary keys).
# 4: the 95 % interval never collapses at 0 (noise-dominated rule); MC standard errors;
#    only the points3d rows with on_surface (summary: excluded_target_ids, excluded_reasons,
#    and the adjustment's `scale`).
# 6: the noise-bias scale is the middle of its linear and quadratic bounds (1.707, not 2.414),
#    u_bias 0.325 x bias (issue 21: the old scale over-corrected on every rendered set).
# 7: the scale rectangular between 0 and 2.414 (1.207), u_bias 0.617 x bias: separated
#    extremes (folded, held-out scenes) have s < 1 (issue 20; coverage_interval docstring).
SPEC = StageSpec("flatness", 7)


def summary_rows(result: FlatnessResult, scope: str) -> list[dict[str, object]]:
    exact = result.flatness_mm
    rows: list[dict[str, object]] = []

    def add(
        method: str, value: float | None, normal: np.ndarray | None, seconds: float | None
    ) -> None:
        if value is None:
            return
        n = normal if normal is not None else np.full(3, np.nan)
        rows.append(
            {
                "scope": scope,
                "method": method,
                "flatness_mm": float(value),
                "gap_to_exact_mm": float(value) - exact,
                "n_points": result.n_points,
                "nx": float(n[0]),
                "ny": float(n[1]),
                "nz": float(n[2]),
                "seconds": seconds,
            }
        )

    add("exact", exact, result.normal, None)
    add("lp", result.lp_flatness_mm, None, None)
    add("lsq", result.lsq_flatness_mm, result.lsq_normal, None)
    add("de-pso", result.de_pso_flatness_mm, result.de_pso_normal, result.de_pso_seconds)
    return rows


def flatness_tables(points: pd.DataFrame, result: FlatnessResult) -> dict[str, pd.DataFrame]:
    """The stage's tables from a FlatnessResult (also used by the CLI without a store)."""
    contact = np.zeros(len(points), dtype=bool)
    contact[list(result.contact_indices)] = True
    panel_dev = np.full(len(points), np.nan)
    rows = summary_rows(result, "all")
    if result.per_panel:
        for label, sub in result.per_panel.items():
            panel_dev[sub.point_indices] = sub.deviations_mm
            rows += summary_rows(sub, str(label))
    deviations = pd.DataFrame(
        {
            "target_id": points["target_id"].astype(str).to_numpy(),
            "dev_mm": result.deviations_mm,
            "lsq_dev_mm": result.lsq_deviations_mm,
            "panel": points["panel"].to_numpy(),
            "panel_dev_mm": panel_dev,
            "is_contact": contact,
        }
    )
    history = result.de_pso_history if result.de_pso_history is not None else np.empty(0)
    convergence = pd.DataFrame(
        {
            "generation": np.arange(len(history), dtype=np.int64),
            "best_flatness_mm": history.astype(float),
            "gap_to_exact_mm": history.astype(float) - result.flatness_mm,
        }
    )
    return {
        "deviations": deviations,
        "flatness_summary": pd.DataFrame(rows, columns=FLATNESS_SUMMARY.column_names),
        "convergence": convergence,
    }


def evaluate_points_table(points: pd.DataFrame, params: FlatnessParams) -> FlatnessResult:
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=np.float64)
    panel = points["panel"].to_numpy() if points["panel"].notna().any() else None
    return evaluate_flatness(xyz, params, panel=panel)


def _compute(
    writer: StageWriter, params: FlatnessParams, inputs: dict[str, StageRef], store: Store
) -> None:
    source = points_input(inputs)
    stored = store.read_table(source, POINTS3D)
    excluded = excluded_targets(stored, source.dir)
    points = surface_points(stored)
    result = evaluate_points_table(points, params)
    tables = flatness_tables(points, result)
    cov = read_points_covariance(
        source.dir,
        lambda schema: store.read_table(source, schema),
        points["target_id"].astype(str).tolist(),
    )
    bar = Progress("flatness uncertainty", params.uncertainty.most_draws(), unit="draw")
    unc = points_uncertainty(
        points, params, cov, progress=lambda done, _cap: bar.update(done, adaptive_note(params))
    )
    bar.close()
    writer.write_table(DEVIATIONS, tables["deviations"])
    writer.write_table(FLATNESS_SUMMARY, tables["flatness_summary"])
    writer.write_table(CONVERGENCE, tables["convergence"])
    writer.write_table(FLATNESS_UNCERTAINTY, uncertainty_table(unc))
    why = no_uncertainty_reason(params, "adjust" in inputs, cov is not None)
    summary = summary_with_uncertainty(result, unc, why)
    summary["excluded_target_ids"] = sorted(excluded)
    summary["excluded_reasons"] = excluded
    adjusted = Path(source.dir) / "adjust_summary.json"
    # What fixed the scale ("bars", "distances", "calibration", "unknown"); None: imported points.
    summary["scale"] = json.loads(adjusted.read_text()).get("scale") if adjusted.is_file() else None
    writer.write_json("summary.json", summary)


def run(
    store_root: str, params: FlatnessParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
