"""Path planning: the default plan's size and coverage, route optimisation, rejections."""

from __future__ import annotations

import itertools

import numpy as np
import pydantic
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.geometry.kinematics import PlatformMount, world_from_rig
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose, route_length_mm
from ivmp_core.planning.route import path_order
from ivmp_core.simulation.scene import SceneParams, build_scene


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneParams())


@pytest.fixture(scope="module")
def plan(scene):
    return plan_stations(scene, default_rig(), PlanParams())


def test_default_plan_is_the_papers_48_images(plan):
    assert len(plan.stations) == 24
    assert len(plan.images) == 48
    st = plan.stations
    assert set(st["attitude"]) == {"horizontal", "vertical"}
    assert set(st["yaw_deg"]) == {45.0, 135.0}
    assert set(st["roll_deg"]) == {0.0, 90.0}
    assert st["lift_mm"].between(450.0, 2500.0).all()
    assert np.array_equal(st["station_id"], np.arange(24))
    assert (
        plan.images.groupby("station_id")["camera"].apply(sorted) == [["assistant", "main"]] * 24
    ).all()


def test_every_target_is_covered(plan, scene):
    cov = plan.coverage
    assert len(cov) == len(scene.target_id)
    assert cov["covered"].all()
    assert cov["n_images"].min() >= 4
    assert cov["n_stations"].min() >= 2
    assert cov["best_angle_deg"].min() >= 30.0
    assert cov["min_incidence_deg"].max() <= 65.0


def test_station_poses_look_at_45_degrees(plan):
    mount = PlatformMount()
    for row in plan.stations.itertuples():
        pose = world_from_rig(
            row.agv_x_mm,
            row.agv_y_mm,
            row.agv_heading_deg,
            row.lift_mm,
            row.yaw_deg,
            row.pitch_deg,
            row.roll_deg,
            mount,
        )
        np.testing.assert_array_equal(planned_pose(row._asdict(), mount), pose)
        # Rig bisector = platform forward axis; the panel normal towards the platform is -y.
        forward = pose[:3, :3] @ np.array(
            [-np.sin(np.radians(mount.rig_yaw_deg)), 0.0, np.cos(np.radians(mount.rig_yaw_deg))]
        )
        assert np.degrees(np.arccos(forward @ [0.0, 1.0, 0.0])) == pytest.approx(45.0)
        # Platform rotation centre at the standoff.
        assert row.agv_y_mm == pytest.approx(-2500.0)


def test_route_beats_the_naive_order(plan):
    st = plan.stations
    assert plan.route_length_mm < plan.naive_route_length_mm / 3
    # One pass along the antenna: the AGV never turns back.
    assert np.all(np.diff(st["agv_x_mm"]) >= 0) or np.all(np.diff(st["agv_x_mm"]) <= 0)
    span = st["agv_x_mm"].max() - st["agv_x_mm"].min()
    assert plan.route_length_mm == pytest.approx(span)
    assert route_length_mm(st) == pytest.approx(st["travel_mm"].sum())
    assert (st["move_s"] > 0).all()


def test_plan_is_deterministic(plan, scene):
    again = plan_stations(scene, default_rig(), PlanParams())
    assert again.stations.equals(plan.stations)
    assert again.coverage.equals(plan.coverage)


def test_two_opt_route_is_optimal_on_small_sets():
    def length(pts, start, order):
        path = np.vstack([start, pts[list(order)]])
        return np.linalg.norm(np.diff(path, axis=0), axis=1).sum()

    rng = np.random.default_rng(3)
    for _ in range(5):
        pts, start = rng.uniform(0, 10000, (7, 2)), np.zeros(2)
        best = min(length(pts, start, p) for p in itertools.permutations(range(7)))
        assert length(pts, start, path_order(pts, start)) <= best * 1.05


@pytest.mark.parametrize(
    ("scene_update", "plan_update", "reason"),
    [
        ({"antenna": {"width_mm": 8000.0}}, {}, "cannot cover the antenna"),
        ({}, {"axis_angle_deg": 0.0}, "intersection angle"),
        ({}, {"standoff_mm": 400.0}, "no station sees"),
        ({}, {"lift_heights_mm": (3000.0,)}, "outside the lift range"),
        ({}, {"axis_angle_deg": 89.0, "max_incidence_deg": 50.0}, "incidence limit"),
        ({}, {"roll_range_deg": (-45.0, 45.0)}, "roll 90.0 deg"),
    ],
)
def test_impossible_geometry_is_rejected(scene_update, plan_update, reason):
    scene = build_scene(SceneParams.model_validate(scene_update))
    with pytest.raises(InputError, match=reason):
        plan_stations(scene, default_rig(), PlanParams.model_validate(plan_update))


def test_hardware_limits_are_enforced():
    with pytest.raises(pydantic.ValidationError):
        PlanParams(platform_speed_deg_s=40.0)
    with pytest.raises(pydantic.ValidationError):
        PlanParams(platform_speed_deg_s=0.01)
    with pytest.raises(pydantic.ValidationError):
        PlanParams(lift_range_mm=(300.0, 2500.0))
