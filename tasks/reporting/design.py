"""Report block "Network design": predicted against achieved uncertainty, the predicted sigma
map and the campaign time with its breakdown (issue 20). One separate block: `section` returns
the HTML and its figure, `insert` puts it into a rendered page before the provenance."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tasks.storage.schemas import IMAGES, PREDICTED_POINTS
from tasks.storage.store import StageRef, Store

ANCHOR = "network-design"


def sigma_map(pred: pd.DataFrame, dpi: int) -> bytes:
    """Predicted normal sigma (um) of every panel target at its design position."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 2.6), dpi=dpi)
    sc = ax.scatter(pred["x_mm"], pred["y_mm"], c=pred["sz_mm"] * 1000.0, s=18, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="predicted sigma z, um")
    ax.set_xlabel("x along the panel, mm")
    ax.set_ylabel("y, mm")
    ax.set_aspect("equal")
    ax.set_title("Predicted sigma before acquisition (network design)")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _row(name: str, predicted: Any, achieved: Any, unit: str) -> str:
    def f(v: Any) -> str:
        return "-" if v is None else f"{float(v):.4f}" if isinstance(v, float) else str(v)

    return f"<tr><td>{html.escape(name)}</td><td>{f(predicted)}</td><td>{f(achieved)}</td><td>{unit}</td></tr>"


def section(
    store: Store,
    inputs: dict[str, StageRef],
    points: pd.DataFrame,
    summary: dict[str, Any],
    dpi: int,
) -> tuple[str, dict[str, bytes]]:
    """(HTML, figures) of the block; empty when the run has no plan stage."""
    plan_ref = inputs.get("plan")
    if plan_ref is None:
        return "", {}
    plan = json.loads((Path(plan_ref.dir) / "plan.json").read_text())
    figures: dict[str, bytes] = {}
    campaign_s = None
    if "acquire" in inputs:
        images = store.read_table(inputs["acquire"], IMAGES)
        if "trigger_device_time_us" in images:
            campaign_s = float(images["trigger_device_time_us"].max()) / 1e6
    rows = [
        _row(
            "flatness u",
            plan.get("predicted_flatness_u_mm"),
            summary.get("flatness_u_mm"),
            "mm",
        )
    ]
    fig_html = ""
    if (Path(plan_ref.dir) / "predicted_points.parquet").is_file():
        pred = store.read_table(plan_ref, PREDICTED_POINTS)
        achieved = points.set_index(points["target_id"].astype(str))
        common = pred[pred["target_id"].isin(achieved.index)]
        for axis in ("sx_mm", "sy_mm", "sz_mm"):
            got = achieved.loc[common["target_id"], axis].to_numpy(dtype=float)
            rows.append(
                _row(
                    f"RMS {axis[:2]}",
                    float(np.sqrt(np.mean(common[axis] ** 2))) if len(common) else None,
                    float(np.sqrt(np.nanmean(got**2))) if len(got) else None,
                    "mm",
                )
            )
        figures["predicted_sigma_map"] = sigma_map(pred, dpi)
        data = base64.b64encode(figures["predicted_sigma_map"]).decode()
        fig_html = f'<img id="predicted_sigma_map" src="data:image/png;base64,{data}" alt="predicted sigma map">'
    acquisition_s = plan.get("predicted_acquisition_s")
    if acquisition_s is None and "predicted_campaign_s" in plan:  # plan.json before version 3
        acquisition_s = plan["predicted_campaign_s"] - plan.get("campaign_breakdown_s", {}).get(
            "calibrating", 0.0
        )
    rows.append(_row("campaign (acquisition)", acquisition_s, campaign_s, "s"))
    breakdown = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{v:.1f}</td></tr>"
        for k, v in plan.get("campaign_breakdown_s", {}).items()
    )
    mode = plan.get("predicted_weakest_mode") or {}
    worst = plan.get("predicted_worst_sigma") or {}
    notes = []
    if mode:
        notes.append(
            f"weakest mode: {html.escape(str(mode.get('shape')))} "
            f"({float(mode.get('sigma_mm', 0.0)):.4f} mm at its peak)"
        )
    if worst:
        notes.append(
            f"worst predicted sigma z {float(worst['sz_mm']):.4f} mm at x={float(worst['x_mm']):.0f}, "
            f"y={float(worst['y_mm']):.0f} mm"
        )
    if plan.get("design_moves"):
        notes.append("design moves: " + html.escape(", ".join(plan["design_moves"])))
    if "target_flatness_u_mm" in plan:
        notes.append(f"target flatness u {plan['target_flatness_u_mm']:.4f} mm")
    if "prediction_note" in plan:
        notes.append(html.escape(plan["prediction_note"]))
    body = (
        f'<h2 id="{ANCHOR}">Network design: predicted and achieved</h2>'
        "<table><tr><th></th><th>predicted (before images)</th><th>achieved</th><th>unit</th></tr>"
        + "".join(rows)
        + "</table><p>"
        + "; ".join(notes)
        + "</p><table><tr><th>campaign part</th><th>predicted s</th></tr>"
        + breakdown
        + "</table>"
        + fig_html
        + "<p>Campaign achieved: the simulated clock at the last trigger (physical seconds; it "
        "includes the simulators' start and the driver's wall-clock latencies times the time scale).</p>"
    )
    return body, figures


def insert(page: str, block: str) -> str:
    """``page`` with ``block`` before its provenance section and a link in its navigation."""
    if not block:
        return page
    page = page.replace('<h2 id="provenance">', block + '<h2 id="provenance">', 1)
    return page.replace("</nav>", f'<a href="#{ANCHOR}">Network design</a></nav>', 1)
