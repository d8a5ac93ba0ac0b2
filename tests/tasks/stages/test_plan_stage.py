"""Plan stage: tables as declared, the default plan's size and coverage, rejected geometry."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.planning.network_design import PredictionParams
from ivmp_core.planning.path_plan import PlanParams
from ivmp_core.simulation.scene import SceneParams
from tasks.stage import run_stage
from tasks.stages import plan
from tasks.storage.schemas import COVERAGE, PLAN_IMAGES, STATIONS
from tasks.storage.store import Store


def test_default_plan_stage(tmp_path: Path) -> None:
    store = Store(tmp_path)
    params = plan.PlanStageParams(scene=SceneParams(), rig=default_rig("quick"), plan=PlanParams())
    res = run_stage(store, plan.SPEC, params, {}, plan._compute)
    stations = store.read_table(res.ref, STATIONS)
    images = store.read_table(res.ref, PLAN_IMAGES)
    cov = store.read_table(res.ref, COVERAGE)
    summary = json.loads((Path(res.ref.dir) / "plan.json").read_text())
    assert len(images) == 2 * len(stations) == summary["n_images"]
    assert 40 <= len(images) <= 56  # the paper's ~48 images
    assert cov["covered"].all() and (cov["n_images"] >= 4).all() and (cov["n_stations"] >= 2).all()
    assert summary["route_length_mm"] < summary["naive_route_length_mm"]
    assert stations["lift_mm"].between(450, 2500).all()
    again = run_stage(store, plan.SPEC, params, {}, plan._compute)
    assert again.cached and again.ref == res.ref


def test_impossible_geometry_is_rejected_and_nothing_stored(tmp_path: Path) -> None:
    store = Store(tmp_path)
    params = plan.PlanStageParams(
        scene=SceneParams(), rig=default_rig("quick"), plan=PlanParams(max_range_mm=1000.0)
    )
    with pytest.raises(InputError, match="cannot cover|no station sees"):
        run_stage(store, plan.SPEC, params, {}, plan._compute)
    assert not any((tmp_path / "stages" / "plan").glob("[!.]*"))


def test_self_mode_campaign_drops_the_plate_views() -> None:
    base = plan.PlanStageParams(scene=SceneParams(), rig=default_rig(), plan=PlanParams())
    own = base.model_copy(update={"predict": PredictionParams(calibration_mode="self")})
    out = {}
    for name, p in (("campaign", base), ("self", own)):
        result, _, pred, ct = plan.plan_and_predict(p)
        out[name] = plan.summary(result, pred, ct, p)
    a, b = out["campaign"], out["self"]
    assert (a["calibration_mode"], b["calibration_mode"]) == ("campaign", "self")
    assert a["plate_views"] == 16 and b["plate_views"] == 0
    views_s = a["campaign_breakdown_s"]["calibrating"]
    assert views_s == pytest.approx(16 * 20.0 + 0.96, rel=0.01)  # 20 s per view (operator)
    assert b["predicted_campaign_s"] == pytest.approx(a["predicted_campaign_s"] - views_s)
    assert b["predicted_acquisition_s"] == pytest.approx(a["predicted_acquisition_s"])
    assert b["campaign_breakdown_s"]["calibrating"] == 0.0
    assert "predicted_flatness_u_mm" in b, b.get("prediction_note")
    # The same normal sigmas within the 200-draw Monte Carlo's noise (ivmp_core/planning tests)
    u_a, u_b = a["predicted_flatness_u_mm"], b["predicted_flatness_u_mm"]
    assert 0.5 * u_a < u_b < 2.0 * u_a
    assert "prediction_note" not in a and "not validated" in b["prediction_note"]
