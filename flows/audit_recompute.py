"""`ivmp audit RUN --recompute` (contract 12): the stored flatness must follow from the stored points.

Hashes and lineage catch a file changed behind its manifest's back; they cannot catch a file
altered together with its manifest (new sha256 written in). Recomputing closes that gap: the
exact minimum zone and the LSQ figures (whole set and per panel), the per-point deviations and
the summary are recomputed from the stored `points3d.parquet` with the parameters the flatness
stage's manifest records, and must equal the stored values bit for bit (the computation is
deterministic; any difference means the points, the figures or the code changed). DE-PSO is not
recomputed. Then the adjustment's residuals and sigma0 (flows.audit_adjustment), the Monte Carlo
uncertainty and the verdict (flows.audit_uncertainty) are; docs/audit.md lists what is covered.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.flatness.evaluation import FlatnessParams
from tasks.stage import StageSpec
from tasks.stages.flatness import evaluate_points_table, flatness_tables
from tasks.storage.schemas import DEVIATIONS, FLATNESS_SUMMARY, POINTS3D
from tasks.storage.stage_outputs import points_input, surface_points
from tasks.storage.store import StageRef, Store

# Figures compared per summary row (scope, method); 'seconds' is a timing, not a result.
_ROW_FIGURES = ("flatness_mm", "gap_to_exact_mm", "n_points", "nx", "ny", "nz")
_SUMMARY_KEYS = ("n_points", "flatness_mm", "lsq_flatness_mm", "max_dev_mm", "min_dev_mm", "rms_mm")
_RECOMPUTED_METHODS = ("exact", "lsq")


def _same(a: Any, b: Any) -> bool:
    """Bit-for-bit equality of two stored numbers (NaN equals NaN)."""
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = float(a), float(b)
        return (np.isnan(fa) and np.isnan(fb)) or fa == fb
    return bool(a == b)


def _show(v: Any) -> str:
    """A stored value as the user reads it: 0.8727479556405375, not np.float64(0.87...)."""
    return repr(v.item() if hasattr(v, "item") else v)


def _flatness_problems(store: Store, run: dict[str, Any]) -> list[str]:
    ref = store.ref_from_run(run, "flatness")
    manifest = store.read_manifest(ref)
    params = FlatnessParams.model_validate(manifest.get("parameters", {}))
    inputs = {n: store.ref_from_run(run, n) for n in manifest.get("inputs", {})}
    source: StageRef = points_input(inputs)
    points_file = Path(source.dir) / f"{POINTS3D.name}.parquet"
    points = surface_points(store.read_table(source, POINTS3D))
    result = evaluate_points_table(points, params)
    fresh = flatness_tables(points, result)
    where = f"from {points_file}"
    problems = []

    stored_rows = store.read_table(ref, FLATNESS_SUMMARY)
    new_rows = fresh["flatness_summary"]
    for _, new in new_rows[new_rows.method.isin(_RECOMPUTED_METHODS)].iterrows():
        old = stored_rows[(stored_rows.scope == new.scope) & (stored_rows.method == new.method)]
        label = f"{new.method} flatness of scope {new.scope!r}"
        if len(old) != 1:
            problems.append(f"{ref.dir}/flatness_summary.parquet: {label} missing")
            continue
        for col in _ROW_FIGURES:
            if not _same(old[col].iloc[0], new[col]):
                problems.append(
                    f"{ref.dir}/flatness_summary.parquet: {label} {col} stored "
                    f"{_show(old[col].iloc[0])}, recomputes to {_show(new[col])} {where}"
                )

    stored_dev = store.read_table(ref, DEVIATIONS)
    new_dev = fresh["deviations"]
    if len(stored_dev) != len(new_dev) or list(stored_dev.target_id) != list(new_dev.target_id):
        problems.append(f"{ref.dir}/deviations.parquet: targets differ from {points_file}")
    else:
        for col in ("dev_mm", "lsq_dev_mm", "panel_dev_mm", "is_contact"):
            a, b = stored_dev[col].to_numpy(), new_dev[col].to_numpy()
            same = (a == b) | (pd.isna(a) & pd.isna(b))
            if not same.all():
                k = int(np.flatnonzero(~same)[0])
                problems.append(
                    f"{ref.dir}/deviations.parquet: {col} of {int((~same).sum())} target(s) "
                    f"does not reproduce (first {stored_dev.target_id.iloc[k]!r}: stored "
                    f"{_show(a[k])}, recomputed {_show(b[k])}) {where}"
                )

    summary = json.loads((Path(ref.dir) / "summary.json").read_text())
    new_summary = result.to_summary()
    for scope, old_s, new_s in _summary_scopes(summary, new_summary):
        for key in _SUMMARY_KEYS:
            if key in old_s and not _same(old_s[key], new_s[key]):
                problems.append(
                    f"{ref.dir}/summary.json: {key} of scope {scope!r} stored {_show(old_s[key])}, "
                    f"recomputes to {_show(new_s[key])} {where}"
                )
    return problems


def _summary_scopes(
    old: dict[str, Any], new: dict[str, Any]
) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    out = [("all", old, new)]
    for label, sub in (new.get("per_panel") or {}).items():
        out.append((label, (old.get("per_panel") or {}).get(label, {}), sub))
    return out


def _other_version(store: Store, run: dict[str, Any], spec: StageSpec, what: str) -> str | None:
    """One line when the run's stage was made by another version of its code than this
    software's: its figures follow from that version's model (e.g. flatness v5's noise-bias
    scale), so comparing them with this version's would blame the run for the code's change."""
    if spec.name not in run.get("stages", {}):
        return None
    ref = store.ref_from_run(run, spec.name)
    made = store.read_manifest(ref).get("stage_version")
    if made == spec.version:
        return None
    sha = (run.get("software") or {}).get("git_sha") or "unknown"
    return (
        f"{ref.dir}/manifest.json: made by {spec.name} stage version {made}, this software is"
        f" version {spec.version}: the {what} is not recomputed (audit it with the software"
        f" that made the run, git {sha})"
    )


def recompute_problems(store: Store, run: dict[str, Any]) -> list[str]:
    """Audit check (flows.audit.AuditCheck): figures that do not reproduce, one line each."""
    if "flatness" not in run.get("stages", {}):
        return [f"run {run.get('run_id')}: no flatness stage to recompute"]
    from flows.audit_adjustment import adjustment_problems
    from flows.audit_uncertainty import uncertainty_problems, verdict_problems
    from tasks.stages import adjust, flatness, report

    problems: list[str] = []
    for what, check, spec in (
        ("flatness", _flatness_problems, None),
        ("adjustment residuals and sigma0", adjustment_problems, adjust.SPEC),
        ("flatness uncertainty", uncertainty_problems, flatness.SPEC),
        ("verdict", verdict_problems, report.SPEC),
    ):
        try:
            other = None if spec is None else _other_version(store, run, spec, what)
            if other is not None:
                problems.append(other)
                continue
            problems += check(store, run)
        except Exception as exc:  # a damaged table is reported, the audit goes on
            problems.append(f"run {run.get('run_id')}: {what} could not be recomputed ({exc})")
    return problems
