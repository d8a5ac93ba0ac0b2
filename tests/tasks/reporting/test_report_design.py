"""Report block "Network design": placed before the provenance, linked from the navigation."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.planning.path_plan import PlanParams
from ivmp_core.simulation.scene import SceneParams
from tasks.reporting import design as report_design
from tasks.stage import run_stage
from tasks.stages import plan
from tasks.storage.store import Store


def test_block_predicted_beside_achieved(tmp_path: Path) -> None:
    store = Store(tmp_path)
    params = plan.PlanStageParams(scene=SceneParams(), rig=default_rig(), plan=PlanParams())
    ref = run_stage(store, plan.SPEC, params, {}, plan._compute).ref
    predicted = json.loads((Path(ref.dir) / "plan.json").read_text())
    pts = pd.read_parquet(Path(ref.dir) / "predicted_points.parquet")
    achieved = pts[["target_id", "sx_mm", "sy_mm", "sz_mm"]].assign(sz_mm=pts["sz_mm"] * 2)
    block, figs = report_design.section(
        store, {"plan": ref}, achieved, {"flatness_u_mm": 0.0123}, 60
    )
    assert figs["predicted_sigma_map"].startswith(b"\x89PNG")
    assert f"{predicted['predicted_flatness_u_mm']:.4f}" in block and "0.0123" in block
    for part in ("driving", "lifting", "rotating", "exposing", "calibrating"):
        assert part in block
    # The acquisition row predicts what the simulated clock measures: the plate campaign apart.
    acq = predicted["predicted_campaign_s"] - predicted["campaign_breakdown_s"]["calibrating"]
    assert predicted["predicted_acquisition_s"] == acq and f"{acq:.4f}" in block
    page = '<nav><a href="#x">x</a></nav><h2 id="provenance">P</h2>'
    out = report_design.insert(page, block)
    assert out.index("Network design: predicted") < out.index('id="provenance"')
    assert '<a href="#network-design">' in out
    assert report_design.insert(page, "") == page
