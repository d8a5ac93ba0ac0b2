"""The report page: one self-contained HTML document (figures as data-URI PNGs, CSS inline).

No script, no font, no stylesheet or image from anywhere else: the page reads the same on an
air-gapped shop-floor PC, printed, or archived. Sections follow the order a quality engineer
reads: the verdict and the figure, the surface, the uncertainty, the photogrammetry evidence
(residuals, scale bars, gates, rejections), comparisons, the simulation check, provenance.
"""

from __future__ import annotations

import base64
import html
import json
from typing import Any

import pandas as pd

from tasks.reporting.content import ReportContent
from tasks.reporting.selection import excluded_block, scale_note
from tasks.reporting.thumbnails import thumbnails_block
from tasks.reporting.verdict import se_text, verdict_section

CSS = """
body{font-family:"DejaVu Sans",Arial,sans-serif;max-width:1120px;margin:1.5em auto;padding:0 1em;
color:#222;line-height:1.4}
h1{font-size:1.5em;margin:.2em 0}h2{font-size:1.2em;margin:1.6em 0 .4em;border-bottom:2px solid
#ddd;padding-bottom:.2em}
.meta{color:#555;font-size:.9em}
.verdict{border-radius:6px;padding:.8em 1.2em;margin:1em 0;border:3px solid}
.verdict .word{font-size:2.1em;font-weight:bold;letter-spacing:.04em}
.verdict .figure{font-size:1.5em;margin:.2em 0}
.pass{background:#e6f4ea;border-color:#228833}.fail,.not-valid{background:#fde8ea;
border-color:#cc3344}.not-proven,.inconclusive,.no-uncertainty,.no-scale,.no-tolerance{background:#fff6dc;
border-color:#ccaa22}
nav{font-size:.9em;margin:.6em 0}nav a{margin-right:1em;color:#336}
table.t{border-collapse:collapse;font-size:.88em;margin:.4em 0}
table.t td,table.t th{padding:2px 9px;border-bottom:1px solid #ddd;text-align:right}
table.t th{background:#f3f3f3}table.t td:first-child,table.t th:first-child{text-align:left}
td.ok{color:#1d6b2c;font-weight:bold}td.bad{color:#b02030;font-weight:bold}
.missing{color:#6a5a00;background:#fffbe8;border-left:4px solid #ccaa22;padding:.3em .8em}
.row{display:flex;flex-wrap:wrap;gap:1em;align-items:flex-start}.row>div{flex:1 1 320px}
figure{margin:.3em 0}figure img{max-width:100%;display:block}
figcaption{font-size:.85em;color:#444;max-width:560px}
.sim{border:2px dashed #7755aa;padding:.2em 1em 1em;border-radius:6px;background:#f8f5fc}
code,pre{font-size:.85em}details{margin:.3em 0}
"""


def _fmt(v: Any, digits: int = 6) -> str:
    if v is None or (isinstance(v, float) and v != v):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def table(df: pd.DataFrame, max_rows: int | None = None, passed_col: str | None = None) -> str:
    """An HTML table; a boolean `passed_col` is shown as PASS/FAIL in colour."""
    shown = df if max_rows is None else df.head(max_rows)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in shown.columns)
    rows = []
    for rec in shown.itertuples(index=False):
        cells = []
        for col, v in zip(shown.columns, rec, strict=True):
            if col == passed_col:
                cells.append(f'<td class="{"ok" if v else "bad"}">{"PASS" if v else "FAIL"}</td>')
            else:
                cells.append(f"<td>{_fmt(v)}</td>")
        rows.append(f"<tr>{''.join(cells)}</tr>")
    more = ""
    if max_rows is not None and len(df) > max_rows:
        more = (
            f'<p class="meta">first {max_rows} of {len(df)} rows (all in the stage\'s Parquet)</p>'
        )
    return f'<table class="t"><tr>{head}</tr>{"".join(rows)}</table>{more}'


def _kv(rows: list[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><td>{html.escape(k)}</td><td>{_fmt(v)}</td></tr>" for k, v in rows)
    return f'<table class="t">{body}</table>'


def _img(figures: dict[str, bytes], name: str, caption: str) -> str:
    if name not in figures:
        return ""
    data = base64.b64encode(figures[name]).decode()
    return (
        f'<figure id="fig-{name}"><img alt="{html.escape(caption)}" '
        f'src="data:image/png;base64,{data}"><figcaption>{html.escape(caption)}</figcaption>'
        "</figure>"
    )


def _missing(text: str) -> str:
    return f'<p class="missing">Not available: {html.escape(text)}.</p>'


def _surface(c: ReportContent, figures: dict[str, bytes]) -> str:
    s = c.summary
    lsq = f"least-squares peak-to-valley {s['lsq_flatness_mm']:.4f} mm"
    lp = {True: "agrees", False: "DISAGREES", None: "not run"}[s.get("lp_agrees")]
    panels = s.get("per_panel") or {}
    per = "".join(
        f"<li>panel {html.escape(str(k))}: {p['flatness_mm']:.4f} mm"
        + (f" &plusmn; {2 * p['flatness_u_mm']:.4f} mm" if p.get("flatness_u_mm") else "")
        + f" ({p['n_points']} targets)</li>"
        for k, p in panels.items()
    )
    return (
        '<h2 id="surface">Surface</h2>'
        f'<div class="row">{_img(figures, "deviation_map", "Deviation of every target from the minimum-zone mid plane, over the panel outline; triangles mark the contact points that fix the zone (up: upper plane, down: lower plane).")}</div>'
        f'<div class="row">{_img(figures, "deviation_histogram", "Distribution of the deviations; dashed lines are the two zone planes.")}'
        f"<div><p>{lsq}; linear-programming cross-check {lp}.</p>"
        f"{'<ul>' + per + '</ul>' if per else ''}"
        f"{table(c.flatness_table.drop(columns=['nx', 'ny', 'nz']))}</div></div>"
    )


def _uncertainty(c: ReportContent, figures: dict[str, bytes]) -> str:
    s = c.summary
    keys = [
        ("standard uncertainty u [mm]", "flatness_u_mm"),
        ("95 % interval for the true flatness [mm]", "flatness_ci95_mm"),
        ("noise bias of the minimum zone [mm]", "flatness_bias_mm"),
        ("bias-corrected flatness: the estimate [mm]", "flatness_estimate_mm"),
        ("expanded uncertainty U below / above the estimate [mm]", "flatness_expanded_mm"),
        ("raw minimum zone [mm]", "flatness_mm"),
        ("noise-dominated (interval [0, F + 2u])", "flatness_noise_dominated"),
        ("Monte Carlo draws", "flatness_draws"),
        ("interval of the Monte Carlo draws [mm]", "flatness_mc_interval_mm"),
        ("LSQ standard uncertainty [mm]", "lsq_flatness_u_mm"),
    ]
    rows = [
        (
            label,
            s[k]
            if not isinstance(s.get(k), list)
            else "[" + ", ".join(f"{x:.5f}" for x in s[k]) + "]",
        )
        for label, k in keys
        if k in s
    ]
    if isinstance(se := s.get("flatness_mc_se_mm"), dict):
        rows.append(
            (
                "Monte Carlo standard error [mm]",
                ", ".join(f"{k} {se_text(v)}" for k, v in se.items()),
            )
        )
    if isinstance(s.get("uncertainty"), dict):
        rows += [(f"method: {k}", v) for k, v in s["uncertainty"].items()]
    body = (
        _kv(rows)
        if rows
        else _missing(
            "NO UNCERTAINTY: "
            + s.get("flatness_no_uncertainty_reason", "points without covariance or sigmas")
        )
    )
    if c.points[["sx_mm", "sy_mm", "sz_mm"]].notna().all(axis=None):
        fig = _img(
            figures,
            "sigma_along_panel",
            "1-sigma of every target coordinate per axis, along the panel.",
        )
    else:
        fig = _missing("the points carry no per-axis sigmas (sx_mm, sy_mm, sz_mm are empty)")
    return f'<h2 id="uncertainty">Uncertainty</h2><div class="row"><div>{body}</div>{fig}</div>'


def _photogrammetry(c: ReportContent, figures: dict[str, bytes], max_rows: int) -> str:
    out = ['<h2 id="residuals">Image residuals</h2>']
    if "residuals" in c.adjust:
        if c.adjust_summary:
            keep = {k: v for k, v in c.adjust_summary.items() if not isinstance(v, dict | list)}
            ecc = c.adjust_summary.get("eccentricity")
            if isinstance(ecc, dict):  # what the perspective eccentricity correction did
                keep.update({f"eccentricity {k}": v for k, v in ecc.items()})
            out.append(
                "<details><summary>adjustment summary: sigma0 "
                f"{_fmt(keep.get('sigma0'), 4)}, {_fmt(keep.get('n_observations'))} observations,"
                f" {_fmt(keep.get('n_rejected'))} rejected</summary>{_kv(list(keep.items()))}"
                "</details>"
            )
        out.append('<div class="row">')
        out.append(
            _img(
                figures,
                "residuals_per_image",
                "RMS image residual of the observations used, per image.",
            )
        )
        out.append(
            _img(
                figures,
                "residual_histogram",
                "Image residuals in units of their sigma, against the expected chi distribution (2 dof).",
            )
        )
        out.append("</div>")
    else:
        out.append(_missing(c.missing.get("residuals", "no residuals")))
    out.append('<h2 id="scale-bars">Scale-bar check</h2>')
    if "scale_bars" in c.adjust:
        out.append('<div class="row">')
        out.append(table(c.adjust["scale_bars"], passed_col="passed"))
        out.append(
            _img(
                figures,
                "scale_bar_check",
                "Measured minus certified length of every bar, with its limit.",
            )
        )
        out.append("</div>")
    else:
        out.append(_missing(c.missing.get("scale_bars", "no scale bars")))
    out.append('<h2 id="qa">QA gates</h2>')
    if "qa" in c.adjust:
        out.append(table(c.adjust["qa"], passed_col="passed"))
    else:
        out.append(_missing(c.missing.get("qa", "no QA gates")))
    out.append('<h2 id="rejected">Rejected observations</h2>')
    if "rejected_observations" in c.adjust:
        rej = c.adjust["rejected_observations"]
        out.append(f"<p>{len(rej)} observation(s) rejected by the adjustment.</p>")
        if len(rej):
            out.append(table(rej.head(10)))
        if len(rej) > 10:
            out.append(
                f"<details><summary>all {len(rej)} rejected observations</summary>"
                f"{table(rej, max_rows=max_rows)}</details>"
            )
    else:
        out.append(_missing(c.missing.get("rejected_observations", "no rejections table")))
    return "".join(out)


def _convergence(c: ReportContent, figures: dict[str, bytes]) -> str:
    s = c.summary
    if not len(c.convergence):
        return '<h2 id="de-pso">DE-PSO against the exact value</h2>' + _missing(
            "DE-PSO was not run (flatness.method is exact or lsq)"
        )
    gap = s.get("de_pso_gap_mm")
    text = (
        f"DE-PSO (the paper's heuristic) reached {s['de_pso_flatness_mm']:.6f} mm after"
        f" {s.get('de_pso_iterations')} generations; gap to the exact minimum zone"
        f" {gap:+.2e} mm. The exact value is the result; DE-PSO is shown as a cross-check."
    )
    return (
        '<h2 id="de-pso">DE-PSO against the exact value</h2><div class="row">'
        f"{_img(figures, 'de_pso_convergence', 'Best DE-PSO flatness per generation minus the exact minimum zone.')}"
        f"<p>{text}</p></div>"
    )


def _compare(c: ReportContent) -> str:
    out = ['<h2 id="compare">Repeatability and reference</h2>']
    if not c.compare and not c.compare_summary:
        return out[0] + _missing(c.missing.get("compare", "no comparison"))
    if c.compare_summary:
        flat = {k: v for k, v in c.compare_summary.items() if not isinstance(v, dict | list)}
        out.append(_kv(list(flat.items())))
        for k, v in c.compare_summary.items():  # lists of records (per run, per target)
            if isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
                title = html.escape(k.replace("_", " "))
                out.append(f"<h3>{title}</h3>{table(pd.DataFrame(v), max_rows=200)}")
    for name, df in c.compare.items():
        out.append(f"<h3>{html.escape(name.replace('_', ' '))}</h3>{table(df, max_rows=200)}")
    return "".join(out)


def _simulation(c: ReportContent, figures: dict[str, bytes]) -> str:
    if c.truth_check is None:
        return ""
    t = c.truth_check

    def xyz(v: list[float] | None, scale: float = 1000.0, unit: str = " um") -> str:
        return "-" if v is None else ", ".join(f"{x * scale:.2f}" for x in v) + unit

    rows = [
        ("targets: truth / measured", f"{t['n_truth']} / {t['n_measured']}"),
        (
            "matched by ID (coded) / by position (uncoded, within 5 mm)",
            f"{t['n_matched_by_id']} / {t['n_matched_by_position']}",
        ),
        ("RMSE x, y, z after best-fit rigid transform", xyz(t["rmse_mm"])),
        ("max |error| x, y, z", xyz(t["max_abs_mm"])),
        ("RMS of error / reported sigma x, y, z (1 = honest)", xyz(t["normalised_rms"], 1.0, "")),
        ("true flatness of the matched targets [mm]", t["true_flatness_mm"]),
        ("true flatness of all truth targets [mm]", t["true_flatness_all_targets_mm"]),
        ("measured - true flatness, matched targets [mm]", t["flatness_error_mm"]),
        ("95 % interval covers the true flatness", t["ci95_covers_truth"]),
    ]
    if t.get("problem"):
        rows.insert(0, ("no comparison possible", t["problem"]))
    if t.get("simulation"):  # `ivmp demo --simulate observations`
        sim = t["simulation"]
        rows.insert(0, ("simulation", f"{sim['label']}: {sim['description']}"))
    return (
        '<h2 id="simulation">Simulation check (simulated run: errors against truth)</h2>'
        '<div class="sim"><p>This run was simulated. The figures below compare the result with'
        ' the simulation\'s truth; no processing stage read the truth.</p><div class="row">'
        f"{_kv(rows)}{_img(figures, 'truth_errors', 'Coordinate error of every target against truth, per axis.')}"
        "</div></div>"
    )


def _provenance(c: ReportContent, software: dict[str, Any]) -> str:
    rows = []
    for st in c.lineage:
        sha = (st["git_sha"] or "?")[:12] + (" (dirty)" if st["dirty"] else "")
        schemas = ", ".join(f"{k} v{v}" for k, v in sorted(st["schemas"].items())) or "-"
        rows.append(
            f"<tr><td>{html.escape(st['stage'])}</td><td><code>{st['key']}</code></td>"
            f"<td>{st['stage_version']}</td><td>{html.escape(schemas)}</td>"
            f"<td><code>{html.escape(sha)}</code></td>"
            f"<td>{_fmt(str(st['finished_utc'])[:19].replace('T', ' '))}</td></tr>"
        )
    params = "".join(
        f"<details><summary>{html.escape(st['stage'])} parameters</summary><pre>"
        f"{html.escape(json.dumps(st['parameters'], indent=1, sort_keys=True))}</pre></details>"
        for st in c.lineage
    )
    sha = software.get("git_sha") or "?"
    truth = (
        ""
        if c.truth_check is not None
        else "<p>No simulated truth: a measured or imported run.</p>"
    )
    return (
        '<h2 id="provenance">Provenance</h2>'
        f"<p>Run <code>{html.escape(c.run_id or '?')}</code>; report written by ivmp"
        f" {html.escape(str(software.get('package')))}, git <code>{html.escape(sha)}</code>"
        f"{' (dirty)' if software.get('dirty') else ''}.</p>{truth}"
        '<table class="t"><tr><th>stage</th><th>key</th><th>stage version</th>'
        "<th>table schemas</th><th>git</th><th>finished (UTC)</th></tr>"
        f"{''.join(rows)}</table>{params}"
    )


def render_page(
    c: ReportContent, figures: dict[str, bytes], software: dict[str, Any], max_rows: int
) -> str:
    sections = [
        ("verdict", "Verdict"),
        ("surface", "Surface"),
        ("excluded", "Excluded targets"),
        ("uncertainty", "Uncertainty"),
        ("residuals", "Residuals"),
        ("scale-bars", "Scale bars"),
        ("qa", "QA gates"),
        ("de-pso", "DE-PSO"),
        ("rejected", "Rejected"),
        ("images", "Images"),
        ("compare", "Comparison"),
    ]
    if c.truth_check is not None:
        sections.append(("simulation", "Simulation check"))
    sections.append(("provenance", "Provenance"))
    nav = "".join(f'<a href="#{a}">{t}</a>' for a, t in sections)
    finished = next((st["finished_utc"] for st in c.lineage if st["stage"] == "flatness"), "?")
    finished = str(finished)[:19].replace("T", " ")
    return (
        '<!doctype html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(c.title)}</title><style>{CSS}</style></head><body>"
        f'<h1>{html.escape(c.title)}</h1><div class="meta">run {html.escape(c.run_id or "?")}'
        f" &middot; flatness evaluated {html.escape(str(finished or '?'))} UTC</div>"
        f"{verdict_section(c)}{scale_note(c)}<nav>{nav}</nav>{_surface(c, figures)}"
        f"{excluded_block(c, figures)}{_uncertainty(c, figures)}"
        f"{_photogrammetry(c, figures, max_rows)}{thumbnails_block(c.thumbnails)}"
        f"{_convergence(c, figures)}{_compare(c)}"
        f"{_simulation(c, figures)}{_provenance(c, software)}</body></html>"
    )
