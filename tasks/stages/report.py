"""Stage `report`: the inspection report a quality engineer signs, and its Prefect artifacts.

Reads: `points3d` (from `points` or `adjust`), the `flatness` stage, and whatever else the run
has: the adjust stage's residuals, rejected observations, scale bars and QA gates, a `compare`
stage, the acquire stage's simulated truth (for the labelled simulation check only), and the
manifests of every upstream stage (the lineage). Missing tables are named on the page.
Writes: `report.html` (self-contained), `figures/*.png` (the same images), `report.json` (the
verdict and the numbers behind it).

The run id is part of the stage's parameters: the page names its run, so two runs never share
one report directory (a shared one would name only the first).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from ivmp_core.flatness.conformance import RULE_TEXT, DecisionRule
from ivmp_core.params import Params
from tasks.parallel import compute_pool
from tasks.reporting import design as report_design
from tasks.reporting import figures as rf
from tasks.reporting import selection as report_selection
from tasks.reporting.content import ReportContent, collect, mode_note
from tasks.reporting.html import render_page
from tasks.reporting.thumbnails import thumbnails
from tasks.reporting.verdict import headline_figure, unit_of
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.schemas import IMAGES
from tasks.storage.store import StageRef, StageWriter, Store, code_version

# 3: ISO 14253-1 decision rule on the bias-corrected estimate (report.decision_rule);
# 4: the block of targets left out of the flatness (tasks.reporting.selection);
# 5: the quick-resolution "not validated" note gives the 20-seed coverage (issue 21);
# 6: a self-calibrated rig's interval is not validated either (issue 18).
# 7: the quick note gives seeds 91-110 (19 of 20; the estimate over-corrected, issue 21).
# 8: quick-resolution intervals are validated (flatness v6's bias scale; issue 21).
# 9: the self-calibrated rig's note gives adjust v11's figures (seeds 312-319); a figure over
# several panels is not validated (folded scene, quick: 7 of 10 covered).
# 10: the notes give flatness v7's figures (self-calibrated u 0.87x, folded u 0.63x).
# 11: the self-calibrated note pools 23 seeds (111-126 with adjust v13, 312-319).
# 12: a self-calibrated rig's interval is validated (issue 18: 42 of 43 quick seeds covered,
# 19 of 20 at full resolution); an unknown scale makes a tolerance decision NOT PROVEN and
# its figures are written in relative units, not mm.
# 13: a plan designed beyond the paper's is not validated (issue 20: rendered full-resolution
# designed runs' u fell short of their errors).
# 14: a designed plan whose adjustment self-calibrated the distortion on the job is validated
# (plan v8; issue 20), one adjusted with the plate's distortion held is still not.
SPEC = StageSpec("report", 14)


class ReportParams(Params):
    """`[report]`: the inspection report. Without `tolerance_mm` the verdict says so (never pass)."""

    title: str = Field(default="IVMP flatness inspection", min_length=1, max_length=200)
    tolerance_mm: float | None = Field(default=None, gt=0.0, le=1000.0, allow_inf_nan=False)
    decision_rule: DecisionRule = Field(
        default="iso14253-1",
        description="iso14253-1 (uncertainty against the claim) | simple-acceptance (does not"
        " guard against a wrong PASS); see ivmp_core.flatness.conformance",
    )
    figure_dpi: int = Field(default=110, ge=50, le=300)
    max_table_rows: int = Field(default=200, ge=10, le=100_000)  # long tables are cut on the page


class ReportStageParams(Params):
    """What the report stage is keyed by: the `[report]` config and the run it reports on."""

    report: ReportParams = ReportParams()
    run_id: str | None = None
    # The simulated camera profile of a demo ("quick" intervals are not validated).
    camera_profile: str | None = None
    # The simulated scene's panel count (a figure over several panels is not validated).
    panels: int | None = None
    # The plan was designed beyond the paper's (plan.design_moves) and adjusted with the plate's
    # distortion held (adjust.refine_distortion off): not validated (issue 20). Designed and
    # self-calibrated on the job, as a designed plan is by default: validated (report v14).
    designed: bool = False


def stage_params(config: Any, source: Mapping[str, Any]) -> ReportStageParams:
    """The Step parameter function: `config.report` plus the run id the flow puts in `source`."""
    scene = getattr(config, "scene", None)
    simulated = bool(getattr(config, "simulated", False))
    panels = int(scene.antenna.panels) if simulated and scene is not None else None
    return ReportStageParams(
        report=config.report,
        run_id=source.get("run_id"),
        camera_profile=getattr(config, "camera_profile", None),
        panels=panels,
        designed=_designed_with_distortion_held(config),
    )


def _designed_with_distortion_held(config: Any) -> bool:
    """A plan designed beyond the paper's whose adjustment kept the plate's distortion: the
    combination whose rendered proof fell short (issue 20: 8 of 10 covered, u 0.79x)."""
    designed = bool(getattr(getattr(config, "plan", None), "design_moves", ()))
    adjust = getattr(config, "adjust", None)
    return designed and not bool(getattr(adjust, "refine_distortion", False))


def figures(c: ReportContent, dpi: int) -> dict[str, bytes]:
    """Every figure whose data exists, by name (the name is the file stem and the HTML id).

    Each is a pure function of tables, drawn in the compute pool when it is enabled (one
    figure per core at a time; the same bytes as drawn here)."""
    s = c.summary
    normal = np.asarray(s["normal"], dtype=float)
    unit = unit_of(s)
    jobs: dict[str, tuple[Any, ...]] = {
        "deviation_map": (
            rf.deviation_map,
            c.points,
            c.deviations,
            normal,
            s["contact_upper"],
            s["contact_lower"],
            dpi,
            unit,
        ),
        "deviation_histogram": (rf.deviation_histogram, c.deviations, dpi, unit),
    }
    if c.points[["sx_mm", "sy_mm", "sz_mm"]].notna().all(axis=None):
        jobs["sigma_along_panel"] = (rf.sigma_along_panel, c.points, normal, dpi, unit)
    if "residuals" in c.adjust and len(c.adjust["residuals"]):
        jobs["residuals_per_image"] = (rf.residuals_per_image, c.adjust["residuals"], dpi)
        jobs["residual_histogram"] = (rf.residual_histogram, c.adjust["residuals"], dpi)
    if len(c.adjust.get("scale_bars", [])):
        jobs["scale_bar_check"] = (rf.scale_bar_check, c.adjust["scale_bars"], dpi)
    if len(c.convergence):
        jobs["de_pso_convergence"] = (rf.convergence, c.convergence, s["flatness_mm"], dpi)
    if c.truth_errors is not None and len(c.truth_errors):
        jobs["truth_errors"] = (rf.truth_errors, c.truth_errors, dpi)
    if c.all_points is not None and not c.all_points["on_surface"].all():
        jobs["excluded_map"] = (report_selection.excluded_map, c.all_points, normal, dpi, unit)
    drawing = {name: compute_pool.submit(*job) for name, job in jobs.items()}
    return {name: compute_pool.result(future) for name, future in drawing.items()}


def _replayed(store: Store, acquire: StageRef) -> bool:
    """Stored photographs (a replay), not rendered ones: those get thumbnails."""
    images = store.read_table(acquire, IMAGES)
    return (
        "source_path" in images and bool(len(images)) and bool(images["source_path"].notna().all())
    )


def _compute(
    writer: StageWriter, params: ReportStageParams, inputs: dict[str, StageRef], store: Store
) -> None:
    p = params.report
    content = collect(
        store, inputs, p.title, p.tolerance_mm, params.run_id, p.decision_rule,
        interval_note=mode_note(params.camera_profile, params.panels, params.designed),
    )  # fmt: skip
    if "acquire" in inputs and "extract" in inputs and _replayed(store, inputs["acquire"]):
        content.thumbnails = thumbnails(
            store,
            inputs["acquire"],
            inputs["extract"],
            content.adjust.get("residuals"),
            content.adjust.get("rejected_observations"),
        )
    figs = figures(content, p.figure_dpi)
    for name, data in figs.items():
        writer.file(f"figures/{name}.png").write_bytes(data)
    software = code_version()
    page = render_page(content, figs, software, p.max_table_rows)
    block, design_figs = report_design.section(
        store, inputs, content.points, content.summary, p.figure_dpi
    )
    for name, data in design_figs.items():
        writer.file(f"figures/{name}.png").write_bytes(data)
    writer.file("report.html").write_text(report_design.insert(page, block))
    assert content.verdict is not None
    writer.write_json(
        "report.json",
        {
            "run_id": params.run_id,
            "verdict": vars(content.verdict),
            "tolerance_mm": p.tolerance_mm,
            "decision_rule": p.decision_rule,
            "interval_validated": content.interval_note is None,
            "interval_note": content.interval_note,
            "decision_rule_text": RULE_TEXT[p.decision_rule],
            "summary": content.summary,
            "simulation_check": content.truth_check,
            "missing": content.missing,
            "figures": sorted(figs),
            "lineage": {st["stage"]: st["key"] for st in content.lineage},
            "software": software,
        },
    )


def artifact_markdown(report: dict[str, Any], path: Path) -> str:
    s, v = report["summary"], report["verdict"]
    tol = report["tolerance_mm"]
    rows = [
        ("verdict", f"**{v['headline']}**: {v['reason']}"),
        ("flatness", headline_figure(s)),
        ("decision rule", report.get("decision_rule_text", "-")),
        (
            "95 % interval",
            report.get("interval_note")
            or "coverage measured on simulated observations (bench/coverage.py)",
        ),
        ("tolerance", "no tolerance given" if tol is None else f"{tol:.4f} mm"),
        ("flatness, LSQ peak-to-valley", f"{s['lsq_flatness_mm']:.4f} mm"),
        (
            "flatness, DE-PSO",
            "not run"
            if s.get("de_pso_flatness_mm") is None
            else f"{s['de_pso_flatness_mm']:.6f} mm (gap {s['de_pso_gap_mm']:+.1e} mm)",
        ),
        ("targets", str(s["n_points"])),
        ("report", f"`{path}`"),
    ]
    if (sim := report.get("simulation_check")) and sim.get("flatness_error_mm") is not None:
        rows.append(("simulation: measured - true flatness", f"{sim['flatness_error_mm']:+.4f} mm"))
    table = "\n".join(f"| {k} | {val} |" for k, val in rows)
    return f"## {v['headline']}: panel flatness\n\n| | |\n|---|---|\n{table}\n"


def run(
    store_root: str, params: ReportStageParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
