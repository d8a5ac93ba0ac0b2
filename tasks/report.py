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
from prefect import task

from ivmp_core.flatness.conformance import RULE_TEXT
from ivmp_core.params import Params
from tasks import compute_pool, report_design, report_selection
from tasks import report_figures as rf
from tasks.report_content import NOT_VALIDATED, ReportContent, collect
from tasks.report_html import render_page
from tasks.report_thumbnails import thumbnails
from tasks.report_verdict import headline_figure
from tasks.schemas import FLATNESS_SUMMARY, IMAGES
from tasks.stage import StageResult, StageSpec, run_stage, stage_task_options
from tasks.stage_params import ReportParams
from tasks.store import StageRef, StageWriter, Store, code_version

# 3: ISO 14253-1 decision rule on the bias-corrected estimate (report.decision_rule);
# 4: the block of targets left out of the flatness (tasks.report_selection).
SPEC = StageSpec("report", 5)


class ReportStageParams(Params):
    """What the report stage is keyed by: the `[report]` config and the run it reports on."""

    report: ReportParams = ReportParams()
    run_id: str | None = None
    # The simulated camera profile of a demo ("quick" intervals are not validated).
    camera_profile: str | None = None


def stage_params(config: Any, source: Mapping[str, Any]) -> ReportStageParams:
    """The Step parameter function: `config.report` plus the run id the flow puts in `source`."""
    return ReportStageParams(
        report=config.report,
        run_id=source.get("run_id"),
        camera_profile=getattr(config, "camera_profile", None),
    )


def figures(c: ReportContent, dpi: int) -> dict[str, bytes]:
    """Every figure whose data exists, by name (the name is the file stem and the HTML id).

    Each is a pure function of tables, drawn in the compute pool when it is enabled (one
    figure per core at a time; the same bytes as drawn here)."""
    s = c.summary
    normal = np.asarray(s["normal"], dtype=float)
    jobs: dict[str, tuple[Any, ...]] = {
        "deviation_map": (
            rf.deviation_map,
            c.points,
            c.deviations,
            normal,
            s["contact_upper"],
            s["contact_lower"],
            dpi,
        ),
        "deviation_histogram": (rf.deviation_histogram, c.deviations, dpi),
    }
    if c.points[["sx_mm", "sy_mm", "sz_mm"]].notna().all(axis=None):
        jobs["sigma_along_panel"] = (rf.sigma_along_panel, c.points, normal, dpi)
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
        jobs["excluded_map"] = (report_selection.excluded_map, c.all_points, normal, dpi)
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
        interval_note=NOT_VALIDATED.get(params.camera_profile or ""),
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


def _markdown(report: dict[str, Any], path: Path) -> str:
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


def publish_artifacts(store: Store, result: StageResult, flatness: StageRef) -> None:
    """Prefect artifacts of the run: a markdown summary, the flatness table, a link to the page."""
    import json

    from prefect.artifacts import (
        create_link_artifact,
        create_markdown_artifact,
        create_table_artifact,
    )

    stage_dir = Path(result.ref.dir)
    report = json.loads((stage_dir / "report.json").read_text())
    path = stage_dir / "report.html"
    create_markdown_artifact(
        key="ivmp-report", markdown=_markdown(report, path), description="IVMP inspection summary"
    )
    flat = store.read_table(flatness, FLATNESS_SUMMARY)
    rows = [
        {str(k): (None if isinstance(v, float) and v != v else v) for k, v in r.items()}
        for r in flat[["scope", "method", "flatness_mm", "gap_to_exact_mm", "n_points"]].to_dict(
            orient="records"
        )
    ]
    create_table_artifact(
        key="ivmp-flatness", table=rows, description="Flatness by scope and method (mm)"
    )
    create_link_artifact(
        key="ivmp-report-link",
        link=path.as_uri(),
        link_text=f"inspection report ({report['verdict']['headline']})",
        # The UI shows no href for a file:// link, so the path is spelled out for copying.
        description=f"Self-contained HTML report, on the store's machine: {path}",
    )


@task(**stage_task_options(SPEC))
def report_task(
    store_root: str, params: ReportStageParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    result = run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
    publish_artifacts(Store(store_root), result, inputs["flatness"])
    return result
