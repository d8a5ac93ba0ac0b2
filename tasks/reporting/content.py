"""What the report says, gathered from the store: the verdict, the tables that exist, the lineage.

Every section of the report is optional except the flatness: a run imported from a points file
has no adjustment, a run without a comparison has no repeatability table. `collect` reads what
the run's stages hold and records, for each missing section, one line saying why it is missing;
the page shows that line instead of an empty section. Truth (simulated runs only) is read from
the acquire stage's `truth_targets.parquet` and used by the labelled simulation check alone.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.flatness.comparison import fit_rigid, match_targets
from ivmp_core.flatness.conformance import DecisionRule
from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
from tasks.flatness_uncertainty import summary_conformance
from tasks.storage import schemas
from tasks.storage.schemas import CONVERGENCE, DEVIATIONS, FLATNESS_SUMMARY, POINTS3D, TRUTH_TARGETS
from tasks.storage.stage_outputs import points_input, surface_points
from tasks.storage.store import StageRef, Store

# Modes whose 95 % interval did not cover the truth as often as it says, on rendered runs: the
# report says so, and the ISO rule gives NOT PROVEN rather than decide on such an interval.
# None now: the quick resolution's note was lifted with flatness v6's noise-bias scale (issue 21:
# untuned quick demos 111-130 cover in 18 of 20, estimate - true -0.003 mm, u / RMS error 1.16;
# 91-110, on which the scale was chosen, 19 of 20; full resolution 72-90 19 of 19).
NOT_VALIDATED: dict[str, str] = {}

# A self-calibrated network (calibrate.mode = "self": intrinsics and relative pose adjusted) is
# validated like the plate-calibrated one (report v12, issue 18): rendered demos of the default
# scene, none tuned on, covered the truth in 42 of 43 at quick resolution (seeds 111-146 and
# 312-319; sigma / RMSE 0.81 / 0.89 / 1.11, u 1.07x the RMS error) and in 19 of 20 at full
# resolution (131-150; 1.39 / 1.00 / 1.08, u 1.19x). x, along the panel, carries the bars' scale
# (docs/flatness_interval.md).

# A figure over several panels (a folded assembly: points3d.panel holds more than one panel):
# on 10 rendered quick demos of configs/scenes/folded_panels.toml (seeds 411-420) the 95 %
# interval covered the truth 7 times (flatness v6 and v7), u / RMS error 0.63, two misses below
# the truth (the side that can pass a part wrongly), while the points' sigmas were honest
# (1.12 / 1.02 / 1.11); the held-out two-panel 8 m scene covered 7 of 8 (seeds 521-528). The
# estimator fed an exact covariance scatters 1.14-1.16x its draws on this geometry
# (bench/flatness_estimator.py; docs/flatness_interval.md). Full resolution: not measured.
MULTI_PANEL_NOT_VALIDATED = (
    "interval not validated for a figure over several panels: on 10 rendered quick demos of"
    " the folded four-panel scene (seeds 411-420, issue 20) it covered the truth 7 times of 10,"
    " two misses below it, u 0.63x the RMS error"
)

# A plan designed beyond the paper's (plan.design_moves: `ivmp demo --target-u-mm U`) and
# adjusted with the plate's distortion held (adjust.refine_distortion off), report v13-v14,
# issue 20. Rendered full-resolution demos of the default scene designed to 0.003 mm (v7 design:
# 118 stations, 32 plate views; seeds 701-710, none tuned on) covered the truth 8 times of 10,
# u 0.79x the RMS error: the panel's field-dependent centring bias (the dot edges' blur over the
# lens's vignetting, bench/noise_structure.py) bends the network when the distortion is the
# plate's. Self-calibrated on the job, as a designed plan is by default since plan v8, the same
# images cover 10 of 10 (u 1.24x), and the v8 design (72 stations, seeds 711-720) 10 of 10,
# u 1.13x, sigma / RMSE 0.95 / 0.96 / 0.96 (docs/network_design.md): those are validated.
DESIGNED_PLAN_NOT_VALIDATED = (
    "interval not validated for a designed plan adjusted with the plate's distortion held"
    " (adjust.refine_distortion = false): rendered full-resolution demos of the default scene"
    " designed to 0.003 mm covered the truth 8 times of 10, u 0.79x the RMS error (issue 20)"
)

# Adjust-stage tables the report shows (file stem = schema name; agreed in the helpers' brief).
ADJUST_TABLES = ("residuals", "rejected_observations", "scale_bars", "qa")


@dataclass(frozen=True)
class Verdict:
    """The decision on the panel: `status` is pass | fail | not-proven | no-tolerance |
    no-uncertainty | no-scale | not-valid; `headline` the word shown; `reason` one sentence;
    `verdict` PASS | FAIL | NOT PROVEN (None without a tolerance); `decision_rule` the rule's
    name."""

    status: str
    headline: str
    reason: str
    verdict: str | None = None
    decision_rule: str | None = None


@dataclass
class ReportContent:
    title: str
    run_id: str | None
    tolerance_mm: float | None
    summary: dict[str, Any]
    points: pd.DataFrame
    deviations: pd.DataFrame
    flatness_table: pd.DataFrame
    convergence: pd.DataFrame
    adjust: dict[str, pd.DataFrame] = field(default_factory=dict)
    adjust_summary: dict[str, Any] | None = None
    compare: dict[str, pd.DataFrame] = field(default_factory=dict)
    compare_summary: dict[str, Any] | None = None
    truth_errors: pd.DataFrame | None = None
    truth_check: dict[str, Any] | None = None
    lineage: list[dict[str, Any]] = field(default_factory=list)
    missing: dict[str, str] = field(default_factory=dict)
    verdict: Verdict | None = None
    all_points: pd.DataFrame | None = None  # every points3d row, on_surface or not
    thumbnails: list[tuple[str, bytes, str]] = field(default_factory=list)  # replayed images
    interval_note: str | None = None  # why the 95 % interval is not validated (None: it is)


def decide(
    summary: dict[str, Any],
    tolerance_mm: float | None,
    failed_gates: list[str],
    rule: DecisionRule = "iso14253-1",
    interval_note: str | None = None,
) -> Verdict:
    """Conformance decision on the flatness summary by `rule` (ivmp_core.flatness.conformance);
    a failed QA gate makes the figure no measurement result: NOT PROVEN whatever the rule, and so
    does an unknown scale (``summary["scale"] == "unknown"``: no bar or known distance, the figure
    is in arbitrary units); an interval not validated (`interval_note` says why) proves nothing
    under the ISO rule."""
    if tolerance_mm is None:
        if failed_gates:
            return Verdict(
                "not-valid",
                "NOT VALID",
                f"QA gate(s) failed: {', '.join(failed_gates)}; the figure is not a measurement"
                " result.",
            )
        return Verdict(
            "no-tolerance",
            "NO TOLERANCE GIVEN",
            "set report.tolerance_mm in the run's config to get a pass/fail decision.",
        )
    if failed_gates:
        return Verdict(
            "not-valid",
            "NOT PROVEN",
            f"QA gate(s) failed: {', '.join(failed_gates)}; the figure is not a measurement"
            " result, so conformance is not proven.",
            "NOT PROVEN",
            rule,
        )
    if summary.get("scale") == "unknown":
        return Verdict(
            "no-scale",
            "NOT PROVEN",
            "the scale is unknown (no scale bar or known distance): the flatness is a scale-free"
            " relative value and cannot be held against a tolerance in mm; give"
            " adjust.scale_distances or bars.",
            "NOT PROVEN",
            rule,
        )
    if interval_note is not None and rule == "iso14253-1":
        return Verdict(
            "not-proven",
            "NOT PROVEN",
            f"{interval_note}, so it cannot prove conformance or non-conformance.",
            "NOT PROVEN",
            rule,
        )
    c = summary_conformance(summary, tolerance_mm, rule)
    status = {"PASS": "pass", "FAIL": "fail"}.get(c.verdict, "not-proven")
    if c.verdict == "NOT PROVEN" and summary.get("flatness_ci95_mm") is None:
        status = "no-uncertainty"
    return Verdict(status, c.verdict, c.reason, c.verdict, rule)


def _schema(name: str) -> schemas.TableSchema | None:
    for obj in vars(schemas).values():
        if isinstance(obj, schemas.TableSchema) and obj.name == name:
            return obj
    return None


def _optional_table(store: Store, ref: StageRef, name: str) -> pd.DataFrame | str:
    """The stage's table `name`, or a one-line reason it cannot be shown."""
    schema = _schema(name)
    if not (Path(ref.dir) / f"{name}.parquet").is_file():
        return f"the {ref.stage} stage wrote no {name}.parquet"
    if schema is None:
        return f"{name}.parquet has no declared schema in tasks/storage/schemas.py"
    return store.read_table(ref, schema)


def _optional_json(ref: StageRef, name: str) -> dict[str, Any] | None:
    path = Path(ref.dir) / name
    return json.loads(path.read_text()) if path.is_file() else None


def lineage(store: Store, inputs: dict[str, StageRef]) -> list[dict[str, Any]]:
    """Every upstream stage (walked through the manifests' input keys), upstream first."""
    seen: dict[tuple[str, str], dict[str, Any]] = {}

    def visit(stage: str, key: str) -> None:
        if (stage, key) in seen:
            return
        ref = StageRef(stage, key, str(store.stage_dir(stage, key)))
        manifest = store.read_manifest(ref)
        for up_stage, up_key in sorted(manifest.get("inputs", {}).items()):
            visit(up_stage, up_key)
        code = manifest.get("code_version") or {}
        seen[(stage, key)] = {
            "stage": stage,
            "key": key,
            "stage_version": manifest.get("stage_version"),
            "schemas": manifest.get("schemas") or {},
            "git_sha": code.get("git_sha"),
            "dirty": code.get("dirty"),
            "package": code.get("package"),
            "finished_utc": (manifest.get("timings") or {}).get("finished_utc"),
            "parameters": manifest.get("parameters") or {},
        }

    for name, ref in sorted(inputs.items()):
        visit(name, ref.key)
    return list(seen.values())


def interval_note_of(note: str | None, points: pd.DataFrame | None = None) -> str | None:
    """Why the interval is not validated: `note` (the mode's), else a figure over several
    panels (`points`, the flatness's points, name more than one: `MULTI_PANEL_NOT_VALIDATED`),
    else None."""
    if note is None and points is not None and "panel" in points:
        if points["panel"].dropna().nunique() > 1:
            return MULTI_PANEL_NOT_VALIDATED
    return note


def mode_note(camera_profile: str | None, panels: int | None, designed: bool = False) -> str | None:
    """The run's mode's note: the camera profile's (`NOT_VALIDATED`), else a simulated scene of
    several panels (`MULTI_PANEL_NOT_VALIDATED`), else a plan designed beyond the paper's
    (``designed``: `DESIGNED_PLAN_NOT_VALIDATED`), else None."""
    note = NOT_VALIDATED.get(camera_profile or "")
    if note is None and (panels or 1) > 1:
        return MULTI_PANEL_NOT_VALIDATED
    if note is None and designed:
        return DESIGNED_PLAN_NOT_VALIDATED
    return note


def run_interval_note(
    store: Store,
    run: dict[str, Any],
    camera_profile: str | None,
    panels: int | None,
    designed: bool = False,
) -> str | None:
    """`interval_note_of` for a stored run, from what its report stage read: the mode and the
    flatness's points (for audits)."""
    present = [n for n in ("adjust", "network_adjust", "points") if n in run.get("stages", {})]
    stages = {n: store.ref_from_run(run, n) for n in present}
    note = mode_note(camera_profile, panels, designed)
    if not stages:
        return note
    points = surface_points(store.read_table(points_input(stages), POINTS3D))
    return interval_note_of(note, points)


def simulation_check(
    points: pd.DataFrame, truth: pd.DataFrame, summary: dict[str, Any]
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Errors of the measured points against simulated truth.

    Targets correspond as in `ivmp compare` (coded by ID, uncoded by position after a rigid fit;
    `ivmp_core.flatness.comparison.match_targets`). Coordinates are compared in the measured
    frame, truth moved onto it by the best-fit rigid transform over every matched target (the
    adjustment's datum is its own), so errors share axes with the reported sigmas; the flatness
    needs no transform (it is datum-invariant) and is compared with the true flatness of the
    same targets. `normalised_rms` is the per-axis RMS of error / reported sigma: near 1 when
    the reported sigmas are honest.
    """
    true_all = truth[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    meas_all = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    params = FlatnessParams(method="exact")
    check: dict[str, Any] = {
        "n_truth": len(truth),
        "n_measured": len(points),
        "n_matched_by_id": 0,
        "n_matched_by_position": 0,
        "rmse_mm": None,
        "max_abs_mm": None,
        "normalised_rms": None,
        "true_flatness_all_targets_mm": float(evaluate_flatness(true_all, params).flatness_mm),
        "true_flatness_mm": None,
        "flatness_error_mm": None,
        "ci95_covers_truth": None,
        "problem": None,
    }
    empty = pd.DataFrame(columns=["target_id", "dx_mm", "dy_mm", "dz_mm"])
    truth_ids = truth["target_id"].astype(str).tolist()
    ids = points["target_id"].astype(str).tolist()
    try:
        ti, mi = match_targets(truth_ids, true_all, ids, meas_all, what="simulation check")
    except InputError as exc:
        check["problem"] = str(exc)
        return empty, check
    known = set(truth_ids)
    n_id = sum(ids[i] in known for i in mi)
    d = fit_rigid(true_all[ti], meas_all[mi]).residuals_mm  # measured - moved truth
    errors = pd.DataFrame(
        {"target_id": np.array(ids)[mi], "dx_mm": d[:, 0], "dy_mm": d[:, 1], "dz_mm": d[:, 2]}
    )
    sig = points[["sx_mm", "sy_mm", "sz_mm"]].to_numpy(dtype=float)[mi]
    true_flat = float(evaluate_flatness(true_all[ti], params).flatness_mm)
    meas_flat = float(evaluate_flatness(meas_all[mi], params).flatness_mm)
    ci = summary.get("flatness_ci95_mm")
    check.update(
        n_matched_by_id=n_id,
        n_matched_by_position=int(len(mi) - n_id),
        rmse_mm=[float(v) for v in np.sqrt(np.mean(np.square(d), axis=0))],
        max_abs_mm=[float(v) for v in np.max(np.abs(d), axis=0)],
        normalised_rms=[float(v) for v in np.sqrt(np.mean(np.square(d / sig), axis=0))]
        if np.isfinite(sig).all()
        else None,
        true_flatness_mm=true_flat,
        flatness_error_mm=meas_flat - true_flat,
        # The stated interval is for the flatness of all measured points: only then comparable.
        ci95_covers_truth=None
        if ci is None or len(mi) != len(points)
        else bool(ci[0] <= true_flat <= ci[1]),
    )
    return errors, check


def read_adjust_tables(
    store: Store, ref: StageRef
) -> tuple[dict[str, pd.DataFrame], dict[str, str]]:
    """The adjust stage's ADJUST_TABLES that exist, and a one-line reason for each missing."""
    tables, missing = {}, {}
    for name in ADJUST_TABLES:
        table = _optional_table(store, ref, name)
        if isinstance(table, str):
            missing[name] = table
        else:
            tables[name] = table
    return tables, missing


def failed_gates(adjust: dict[str, pd.DataFrame]) -> list[str]:
    """The adjustment's failed QA gates (its gates include the scale-bar check)."""
    if "qa" in adjust:
        qa = adjust["qa"]
        return [str(g) for g in qa.loc[~qa["passed"].astype(bool), "gate"]]
    if "scale_bars" in adjust:
        bars = adjust["scale_bars"]
        return [f"scale bar {b}" for b in bars.loc[~bars["passed"].astype(bool), "bar_id"]]
    return []


def collect(
    store: Store,
    inputs: dict[str, StageRef],
    title: str,
    tolerance_mm: float | None,
    run_id: str | None,
    decision_rule: DecisionRule = "iso14253-1",
    interval_note: str | None = None,
) -> ReportContent:
    flat = inputs["flatness"]
    all_points = store.read_table(points_input(inputs), POINTS3D)
    points = surface_points(all_points)  # row-aligned with deviations
    summary = json.loads((Path(flat.dir) / "summary.json").read_text())
    content = ReportContent(
        title=title,
        run_id=run_id,
        tolerance_mm=tolerance_mm,
        summary=summary,
        points=points,
        deviations=store.read_table(flat, DEVIATIONS),
        flatness_table=store.read_table(flat, FLATNESS_SUMMARY),
        convergence=store.read_table(flat, CONVERGENCE),
        all_points=all_points,
        interval_note=interval_note,
    )
    if "adjust" in inputs:
        content.adjust, missing = read_adjust_tables(store, inputs["adjust"])
        content.missing.update(missing)
        content.adjust_summary = _optional_json(inputs["adjust"], "adjust_summary.json")
    elif "network_adjust" in inputs:
        why = (
            "free-network adjustment of an imported target network: see the network_adjust "
            "stage's network_poses, network_interior, network_residuals and summary.json"
        )
        content.missing.update(dict.fromkeys(ADJUST_TABLES, why))
    else:
        why = "the points were imported, not adjusted from images (no adjust stage in this run)"
        content.missing.update(dict.fromkeys(ADJUST_TABLES, why))
    if "compare" in inputs:
        ref = inputs["compare"]
        for path in sorted(Path(ref.dir).glob("*.parquet")):
            table = _optional_table(store, ref, path.stem)
            if not isinstance(table, str):
                content.compare[path.stem] = table
        content.compare_summary = _optional_json(ref, "summary.json")
    else:
        content.missing["compare"] = (
            "no comparison was run into this report (ivmp compare: repeatability across runs,"
            " or against a reference instrument)"
        )
    acquire = inputs.get("acquire")
    if acquire is not None and (Path(acquire.dir) / "truth_targets.parquet").is_file():
        truth = store.read_table(acquire, TRUTH_TARGETS)
        content.truth_errors, content.truth_check = simulation_check(points, truth, summary)
        sim_file = Path(acquire.dir) / "simulation.json"  # observation level (tasks.stages.observe)
        if sim_file.is_file() and content.truth_check is not None:
            content.truth_check["simulation"] = json.loads(sim_file.read_text())
    _note_calibration_uncertainty(content)
    content.lineage = lineage(store, inputs)
    interval_note = content.interval_note = interval_note_of(interval_note, points)
    content.verdict = decide(
        summary, tolerance_mm, failed_gates(content.adjust), decision_rule, interval_note
    )
    return content


def _note_calibration_uncertainty(content: ReportContent) -> None:
    """Show beside the uncertainty's method when the calibration's own uncertainty is not in u
    (a rig file without covariance, or propagation switched off): u then understates."""
    how = (content.adjust_summary or {}).get("calibration_uncertainty")
    if isinstance(how, str) and how != "propagated":
        method = content.summary.get("uncertainty")
        method = dict(method) if isinstance(method, dict) else {}
        method["calibration uncertainty"] = f"{how}; u omits the rig calibration's share"
        content.summary["uncertainty"] = method
