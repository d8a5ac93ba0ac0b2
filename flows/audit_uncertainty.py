"""`ivmp audit RUN --recompute`: the uncertainty and the verdict must follow from what is stored.

Part of contract 12's recompute (flows.audit_recompute runs these after the flatness figures):

- sigma columns: every point's sx, sy, sz in `points3d` must be the square root of the stored
  covariance's diagonal (a covariance rewritten alone no longer matches them);
- Monte Carlo uncertainty: recomputed from the stored points and covariance (or sigma columns)
  with the flatness stage's recorded parameters, seed included (the draws are a function of
  them), and compared with `flatness_uncertainty.parquet` and the uncertainty keys of
  `summary.json` (u, interval, estimate, U, bias, standard errors, draws);
- verdict: recomputed by the report's recorded decision rule and tolerance from the flatness
  summary and the adjustment's QA gates, and compared with `report.json` (verdict, status,
  rule, tolerance, the summary it copied) and the headline word of `report.html`.

Figures are compared to a relative 1e-9 (the computation is deterministic; the margin only
absorbs a different BLAS summation order on another machine).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from tasks.flatness_uncertainty import points_uncertainty, uncertainty_table
from tasks.progress import Progress
from tasks.storage.covariance_table import (
    covariance_variances,
    read_points_covariance,
    stored_covariance_path,
)
from tasks.storage.schemas import FLATNESS_UNCERTAINTY, POINTS3D
from tasks.storage.stage_outputs import points_input, surface_points
from tasks.storage.store import StageRef, Store

REL_TOL = 1e-9
# The summary keys the verdict and the page rest on (whole set; per panel likewise).
_FIGURE_KEYS = ("flatness_mm", "flatness_u_mm", "flatness_ci95_mm", "flatness_estimate_mm")


def close(a: Any, b: Any, rel: float = REL_TOL) -> bool:
    """Equal numbers (or lists/dicts of them) to `rel`; NaN equals NaN, None equals None."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k], rel) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(close(x, y, rel) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str):
        return a == b
    if a is None or b is None:
        return a is None and b is None
    fa, fb = float(a), float(b)
    if math.isnan(fa) or math.isnan(fb):
        return math.isnan(fa) and math.isnan(fb)
    if math.isinf(fa) or math.isinf(fb):
        return fa == fb
    return abs(fa - fb) <= rel * max(abs(fa), abs(fb)) + 1e-15


def _flatness_inputs(
    store: Store, run: dict[str, Any]
) -> tuple[StageRef, FlatnessParams, StageRef]:
    ref = store.ref_from_run(run, "flatness")
    manifest = store.read_manifest(ref)
    params = FlatnessParams.model_validate(manifest.get("parameters", {}))
    inputs = {n: store.ref_from_run(run, n) for n in manifest.get("inputs", {})}
    return ref, params, points_input(inputs)


def sigma_column_problems(
    points: Any, cov: FactoredCovariance | np.ndarray, where: Path | None
) -> list[str]:
    """sx, sy, sz of `points` against the square roots of the stored covariance's diagonal."""
    diag = np.sqrt(np.clip(covariance_variances(cov), 0.0, None))
    sig = points[["sx_mm", "sy_mm", "sz_mm"]].to_numpy(dtype=float)
    bad = ~np.isclose(sig, diag, rtol=1e-6, atol=1e-12)
    if not bad.any():
        return []
    row, col = (int(v) for v in np.argwhere(bad)[0])
    return [
        f"{where}: covariance does not match the points' sigmas: {int(bad.sum())} value(s), "
        f"first target {points['target_id'].iloc[row]!r} s{'xyz'[col]}_mm {sig[row, col]!r} "
        f"but sqrt(covariance) {diag[row, col]!r}"
    ]


def uncertainty_problems(store: Store, run: dict[str, Any]) -> list[str]:
    ref, params, source = _flatness_inputs(store, run)
    # The flatness (and so its uncertainty) is of the on-surface points only.
    points = surface_points(store.read_table(source, POINTS3D))
    cov_path = stored_covariance_path(source.dir)
    cov = read_points_covariance(
        source.dir,
        lambda schema: store.read_table(source, schema),
        points["target_id"].astype(str).tolist(),
    )
    problems = [] if cov is None else sigma_column_problems(points, cov, cov_path)
    points_path = Path(source.dir) / f"{POINTS3D.name}.parquet"
    where = f"from {points_path}" + ("" if cov is None else f" and {cov_path}")
    bar = Progress("audit: flatness uncertainty", params.uncertainty.most_draws(), unit="draw")
    unc = points_uncertainty(points, params, cov, progress=lambda d, _t: bar.update(d))
    bar.close()
    fresh = uncertainty_table(unc).set_index(["scope", "method"])
    table_path = Path(ref.dir) / f"{FLATNESS_UNCERTAINTY.name}.parquet"
    stored = store.read_table(ref, FLATNESS_UNCERTAINTY).set_index(["scope", "method"])
    if list(stored.index) != list(fresh.index):
        problems.append(
            f"{table_path}: scopes/methods {list(stored.index)} stored, {list(fresh.index)} "
            f"recomputed {where}"
        )
    else:
        for key in fresh.index:
            for col in fresh.columns:
                a: Any = stored.at[key, col]
                b: Any = fresh.at[key, col]
                if not close(
                    a.item() if hasattr(a, "item") else a, b.item() if hasattr(b, "item") else b
                ):
                    problems.append(
                        f"{table_path}: {col} of {key[1]} scope {key[0]!r} stored {a!r}, "
                        f"recomputes to {b!r} {where}"
                    )
    summary_path = Path(ref.dir) / "summary.json"
    summary = json.loads(summary_path.read_text())
    expected: dict[str, Any] = {} if unc is None else unc.summary_keys("all")
    for key, value in expected.items():
        if not close(summary.get(key), value):
            problems.append(
                f"{summary_path}: {key} stored {summary.get(key)!r}, recomputes to {value!r} "
                f"{where}"
            )
    if unc is None and summary.get("flatness_u_mm") is not None:
        problems.append(
            f"{summary_path}: flatness_u_mm {summary['flatness_u_mm']!r} stored, but "
            f"{points_path} carries no covariance or sigmas to give one"
        )
    return problems


def verdict_problems(store: Store, run: dict[str, Any]) -> list[str]:
    if "report" not in run.get("stages", {}):
        return []
    from tasks.reporting.content import decide, failed_gates, read_adjust_tables, run_interval_note
    from tasks.stages.report import ReportStageParams

    ref = store.ref_from_run(run, "report")
    params = ReportStageParams.model_validate(store.read_manifest(ref).get("parameters", {}))
    p = params.report
    report_path = Path(ref.dir) / "report.json"
    report = json.loads(report_path.read_text())
    flat_ref = store.ref_from_run(run, "flatness")
    summary = json.loads((Path(flat_ref.dir) / "summary.json").read_text())
    problems = []
    for key in _FIGURE_KEYS:
        if not close((report.get("summary") or {}).get(key), summary.get(key)):
            problems.append(
                f"{report_path}: summary {key} {(report.get('summary') or {}).get(key)!r}, "
                f"the flatness stage's summary.json says {summary.get(key)!r}"
            )
    adjust: dict[str, Any] = {}
    if "adjust" in run.get("stages", {}):
        adjust, _ = read_adjust_tables(store, store.ref_from_run(run, "adjust"))
    note = run_interval_note(store, run, params.camera_profile, params.panels, params.designed)
    v = decide(summary, p.tolerance_mm, failed_gates(adjust), p.decision_rule, note)
    stored_v = report.get("verdict") or {}
    for field, value in (
        ("status", v.status),
        ("headline", v.headline),
        ("verdict", v.verdict),
        ("decision_rule", v.decision_rule),
    ):
        if stored_v.get(field) != value:
            problems.append(
                f"{report_path}: verdict {field} {stored_v.get(field)!r} stored, recomputes to "
                f"{value!r} (tolerance {p.tolerance_mm}, rule {p.decision_rule}, from "
                f"{flat_ref.dir}/summary.json)"
            )
    if report.get("tolerance_mm") != p.tolerance_mm:
        problems.append(
            f"{report_path}: tolerance_mm {report.get('tolerance_mm')!r}, the stage parameters "
            f"say {p.tolerance_mm!r}"
        )
    page = Path(ref.dir) / "report.html"
    if page.is_file() and f'<div class="word">{v.headline}</div>' not in page.read_text():
        problems.append(f"{page}: the headline is not the recomputed verdict {v.headline!r}")
    return problems
