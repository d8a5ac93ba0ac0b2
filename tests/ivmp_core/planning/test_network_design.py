"""Network design: sigma model, campaign time, the predicted covariance and bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.planning.campaign_time import CampaignKinematics, campaign_time, travel_time_s
from ivmp_core.planning.design_search import design_plan, poses_of, replay_design
from ivmp_core.planning.network_design import (
    PredictionParams,
    SigmaModel,
    panel_covariance,
    predict,
)
from ivmp_core.planning.observation_sigma import centre_covariance
from ivmp_core.planning.path_plan import PlanParams, plan_stations
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.scene import SceneParams, build_scene


def test_sigma_model_size_and_obliquity() -> None:
    sig, cov = centre_covariance(
        np.array([2.25, 5.0, 10.0]), np.array([2.25, 5.0, 5.0]), np.array([0.0, 0.0, 90.0])
    )
    # 4.5 px round dot: the information-equivalent sigma extraction reports (0.0101-0.0105)
    assert sig[0] == pytest.approx(0.0105, rel=1e-9)
    assert cov[1, 0, 0] == pytest.approx(cov[1, 1, 1]) and cov[1, 0, 1] == pytest.approx(0.0)
    # 10 px round dot: the edge-fit floor 0.0075 sqrt(6 / d)
    assert sig[1] == pytest.approx(0.0075 * np.sqrt(0.6), rel=1e-9)
    # ratio 2 with the major axis along v: v 2^0.75 = 1.68 times as uncertain as u
    assert np.sqrt(cov[2, 1, 1] / cov[2, 0, 0]) == pytest.approx(2**0.75, rel=1e-9)


def test_travel_time_and_campaign_breakdown() -> None:
    assert travel_time_s(1000.0, 500.0, 300.0) == pytest.approx(1000 / 500 + 500 / 300)
    assert travel_time_s(100.0, 500.0, 300.0) == pytest.approx(2 * np.sqrt(100 / 300))
    kin = CampaignKinematics(exposure_s=0.0, readout_s=0.0, plate_view_s=10.0)
    st = pd.DataFrame(
        dict(agv_x_mm=[3000.0], agv_y_mm=[0.0], lift_mm=[450.0], yaw_deg=[0.0], pitch_deg=[0.0])
    ).assign(roll_deg=90.0)
    ct = campaign_time(st, kin, plate_views=3)
    drive = 3000 / 500 + 500 / 300
    roll = 90 / 30 + 30 / 60
    assert ct.breakdown["driving"] == pytest.approx(drive)  # the AGV is the slowest device
    assert ct.breakdown["settling"] == pytest.approx(kin.agv_settle_s)
    assert ct.breakdown["rotating"] == 0.0 and roll < drive
    assert ct.breakdown["calibrating"] == pytest.approx(30.0)
    assert ct.total_s == pytest.approx(drive + kin.agv_settle_s + 30.0)
    # The AGV turns while it drives: a 90 deg turn in place costs the turn's trapezoid.
    turn = campaign_time(st.assign(agv_x_mm=0.0, agv_heading_deg=90.0), kin)
    assert turn.breakdown["driving"] == pytest.approx(90 / 10 + 10 / 20)


@pytest.fixture(scope="module")
def default_network() -> tuple:
    scene = build_scene(SceneParams())
    rig = default_rig()
    plan = plan_stations(scene, rig, PlanParams())
    return scene, rig, poses_of(plan.stations)


def test_prediction_scales_with_the_sigma_and_finds_the_bending(default_network: tuple) -> None:
    scene, rig, poses = default_network
    one = panel_covariance(scene, rig, poses, SigmaModel(), None)
    two = panel_covariance(scene, rig, poses, SigmaModel(scale=2.0), None)
    ratio = np.sqrt(np.diag(two.covariance_mm2) / np.diag(one.covariance_mm2))
    np.testing.assert_allclose(ratio, 2.0, rtol=1e-6)  # sigma0 is held at 1 by construction
    assert len(one.index) == int((scene.kind == "panel").sum())
    pred = predict(scene, rig, poses, PredictionParams(), PlateParams(), ViewParams())
    assert pred.weakest_mode["shape"] == "bending along the panel"  # issue 9's measured cause
    assert 0.0 < pred.calibration_share < 1.0
    assert 0.001 < pred.flatness_u_mm < 0.05
    # The extra calibration variance only adds: every sigma at least the exact-calibration one
    assert (
        pred.points["sz_mm"].to_numpy() >= np.sqrt(np.diag(one.covariance_mm2))[2::3] - 1e-12
    ).all()


def test_design_bad_input() -> None:
    scene = build_scene(SceneParams())
    rig = default_rig()
    args = (ViewParams(), PlateParams(), CampaignKinematics(), PredictionParams())
    for bad in (0.0, -0.01):
        with pytest.raises(InputError, match="positive"):
            design_plan(scene, rig, PlanParams(target_flatness_u_mm=bad), *args)


@pytest.mark.slow
def test_unreachable_target_names_the_best_reachable_u() -> None:
    scene = build_scene(SceneParams())
    rig = default_rig()
    args = (ViewParams(), PlateParams(), CampaignKinematics(), PredictionParams())
    with pytest.raises(InputError, match="best reachable u .* in .* s of campaign"):
        design_plan(scene, rig, PlanParams(target_flatness_u_mm=1e-5, max_campaign_s=440.0), *args)


def test_replayed_design_records_why_each_station_is_there() -> None:
    scene = build_scene(SceneParams())
    rig = default_rig()
    params = PlanParams(design_moves=("rolled_attitude", "plate_views"))
    plan, views, reasons = replay_design(scene, rig, params, ViewParams())
    base = plan_stations(scene, rig, PlanParams())
    assert views == ViewParams()  # the campaign as designed, plate views already in it
    assert reasons.count("paper's plan") == len(base.stations)
    assert set(reasons) == {"paper's plan", "third attitude (rolled 45 deg)"}
    rolled = plan.stations["roll_deg"].to_numpy() == 45.0
    assert [r != "paper's plan" for r in reasons] == rolled.tolist()


@pytest.mark.slow
def test_design_meets_a_reachable_target_and_says_why() -> None:
    scene = build_scene(SceneParams())
    rig = default_rig()
    pp = PredictionParams()
    base = predict(
        scene,
        rig,
        poses_of(plan_stations(scene, rig, PlanParams()).stations),
        pp,
        PlateParams(),
        ViewParams(),
    )
    target = 0.9 * base.flatness_u_mm
    args = (ViewParams(), PlateParams(), CampaignKinematics(), pp)
    design = design_plan(scene, rig, PlanParams(target_flatness_u_mm=target), *args)
    assert design.params.design_moves and design.flatness_u_mm <= target
    plan, views, reasons = replay_design(scene, rig, design.params, design.views)
    again = predict(scene, rig, poses_of(plan.stations), pp, PlateParams(), views)
    assert again.flatness_u_mm == pytest.approx(design.flatness_u_mm, rel=1e-9)  # replayable
    assert design.campaign_s > 0 and design.log[-1]["monte_carlo"]
