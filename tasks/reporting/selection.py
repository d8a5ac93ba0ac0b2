"""Report block: the targets left out of the flatness (surface selection), on a map and listed.

A separate block (its own figure and HTML section) so that the verdict and surface sections of
`report_html` stay as they are. Reads what the report already collected: every points3d row
(`ReportContent.all_points`, with `on_surface`) and the flatness summary's `excluded_reasons`.
"""

from __future__ import annotations

import html

import numpy as np
import pandas as pd

from tasks.reporting import figures as rf
from tasks.reporting.content import ReportContent


def excluded_map(points: pd.DataFrame, normal: np.ndarray, dpi: int, unit: str = "mm") -> bytes:
    """Plan view of every measured target in the zone planes' frame: on-surface targets grey,
    excluded ones as red crosses labelled with their target id."""
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    e1, e2, xlabel, ylabel = rf.plane_axes(normal, unit)
    uv = np.column_stack([xyz @ e1, xyz @ e2])
    off = ~points["on_surface"].astype(bool).to_numpy()
    span = np.ptp(uv, axis=0)
    height = float(np.clip(10.0 * span[1] / max(span[0], 1e-9), 2.5, 7.0)) + 1.2
    with rf._figure(10.0, height, dpi) as (fig, ax):
        ax.scatter(uv[~off, 0], uv[~off, 1], s=14, color="#9a9a9a", label="on the surface")
        ax.scatter(
            uv[off, 0], uv[off, 1], s=90, marker="x", color="#c0392b", linewidths=2.0,
            label="left out of the flatness",
        )  # fmt: skip
        for (u, v), tid in zip(uv[off], points["target_id"][off], strict=True):
            ax.annotate(str(tid), (u, v), xytext=(5, 5), textcoords="offset points", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8)
        ax.set_title(f"{int(off.sum())} of {len(off)} targets left out", fontsize=9)
        return rf._png(fig)


def excluded_block(c: ReportContent, figures: dict[str, bytes]) -> str:
    """The HTML section: map and reasons, or one line saying every target is on the surface."""
    reasons: dict[str, str] = c.summary.get("excluded_reasons") or {}
    head = '<h2 id="excluded">Targets left out of the flatness</h2>'
    if not reasons:
        return head + "<p>Every measured target is on the surface (automatic test and lists).</p>"
    rows = "".join(
        f"<tr><td>{html.escape(t)}</td><td>{html.escape(r)}</td></tr>"
        for t, r in sorted(reasons.items())
    )
    img = ""
    if "excluded_map" in figures:
        from tasks.reporting.html import _img

        img = _img(figures, "excluded_map", "Every measured target; crosses: not in the flatness.")
    return (
        f"{head}<p>{len(reasons)} target(s) are not part of the surface and do not enter the "
        "flatness (override with <code>flatness.include</code> / <code>flatness.exclude</code>)."
        f"</p><div class='row'>{img}<table><tr><th>target</th><th>reason</th></tr>{rows}"
        "</table></div>"
    )


def scale_note(c: ReportContent) -> str:
    """A banner when nothing fixed the scale: every length and the flatness are relative."""
    if c.summary.get("scale") != "unknown":
        return ""
    return (
        '<p class="missing" id="scale-free"><b>Scale unknown.</b> No scale bar and no known '
        "distance fixed the scale of this network: coordinates, lengths and the flatness below "
        "are scale-free relative values in the units of an arbitrary scale (give "
        "<code>adjust.scale_bars</code> or <code>adjust.scale_distances</code>).</p>"
    )
