"""The verdict section of the report and the one-line figure the page, the Prefect artifact and
the CLI share: the bias-corrected estimate with its U and 95 % interval, the raw minimum zone
beside it, labelled (issue 21: the figure and the interval must agree on the page)."""

from __future__ import annotations

import html
from typing import Any

from tasks.reporting.content import ReportContent

# Short rule names for the verdict box (the full text is in report.json and the artifact).
RULE_LABEL = {
    "iso14253-1": "ISO 14253-1 (tolerance reduced by U)",
    "simple-acceptance": "simple acceptance (does NOT guard against a wrong PASS)",
}


def unit_of(s: dict[str, Any]) -> str:
    """The length unit of a flatness summary's figures: mm, or "units" when no bar or known
    distance fixed the network's scale (``scale == "unknown"``: the units of an arbitrary
    scale, as the report's banner says)."""
    return "units" if s.get("scale") == "unknown" else "mm"


def headline_figure(s: dict[str, Any]) -> str:
    """The measurand's estimate, its expanded uncertainty and interval, and the raw minimum zone,
    in one consistent line (plain text: the page, the Prefect artifact and the CLI agree). A run
    of unknown scale gives its figures in relative units, not mm (`unit_of`)."""
    mm = "mm" if unit_of(s) == "mm" else "relative units (scale unknown)"
    if s.get("flatness_ci95_mm") is None:
        why = s.get("flatness_no_uncertainty_reason", "no covariance or sigmas")
        return f"flatness (minimum zone) {s['flatness_mm']:.4f} {mm}, no uncertainty ({why})"
    lo, hi = s["flatness_ci95_mm"]
    est = s.get("flatness_estimate_mm", s.get("flatness_corrected_mm", s["flatness_mm"]))
    below, above = est - lo, hi - est
    text = (
        f"flatness {est:.4f} {mm} (bias-corrected estimate), U = -{below:.4f} / +{above:.4f} {mm}:"
        f" 95 % interval [{lo:.4f}, {hi:.4f}] {mm}; u = {s['flatness_u_mm']:.4f} {mm};"
        f" raw minimum zone {s['flatness_mm']:.4f} {mm}"
        f" (reads high by the noise bias {s.get('flatness_bias_mm', 0.0):.4f} {mm})"
    )
    if s.get("flatness_noise_dominated"):
        text += "; noise-dominated: a flat surface is compatible with the data"
    if (draws := s.get("flatness_draws")) is not None:
        se = s.get("flatness_mc_se_mm") or {}
        text += (
            f"; {draws} Monte Carlo draws, standard error of the interval ends"
            f" {se_text(se.get('ci95_low'))} / {se_text(se.get('ci95_high'))} {mm}"
        )
    return text


def se_text(v: float | None) -> str:
    """A Monte Carlo standard error as shown; None: too few draws to know it."""
    return "unknown (< 500 draws)" if v is None else f"{v:.1e}"


def verdict_section(c: ReportContent) -> str:
    """The page's first section: the verdict word, the figure with its U, tolerance, rule."""
    s, v = c.summary, c.verdict
    assert v is not None
    mm = unit_of(s)
    if s.get("flatness_ci95_mm") is not None:
        lo, hi = s["flatness_ci95_mm"]
        est = s.get("flatness_estimate_mm", s.get("flatness_corrected_mm", s["flatness_mm"]))
        figure = (
            f"Flatness {est:.4f} {mm} &nbsp;&middot;&nbsp; U = &minus;{est - lo:.4f} /"
            f" +{hi - est:.4f} {mm} (95 %)"
        )
    else:
        figure = f"Flatness {s['flatness_mm']:.4f} {mm} (NO UNCERTAINTY)"
    tol = "no tolerance given" if c.tolerance_mm is None else f"tolerance {c.tolerance_mm:.4f} mm"
    if c.interval_note is not None:
        word = c.interval_note.split(":")[0].upper()
        figure += f" &nbsp;&middot;&nbsp; <b>{html.escape(word)}</b>"
    rule = ""
    if v.decision_rule is not None:
        rule = f"rule {RULE_LABEL.get(v.decision_rule, v.decision_rule)} · "
    if s.get("flatness_ci95_mm") is not None:
        lo, hi = s["flatness_ci95_mm"]
        detail = (
            f"{tol}; 95 % interval [{lo:.4f}, {hi:.4f}] {mm}; u {s['flatness_u_mm']:.4f} {mm};"
            f" raw minimum zone {s['flatness_mm']:.4f} {mm}"
            + ("; noise-dominated" if s.get("flatness_noise_dominated") else "")
        )
    else:
        detail = f"{tol}; {headline_figure(s)}"
    return (
        f'<section class="verdict {v.status}" id="verdict"><div class="word">{v.headline}</div>'
        f'<div class="figure">{figure}</div><div>{html.escape(detail)}</div>'
        f"<div>{html.escape(v.reason)}</div>"
        f'<div class="meta">{html.escape(rule)}minimum zone (ISO 12781), {s["n_points"]}'
        " targets</div></section>"
    )
