"""Observation-level simulation: truth projected into planned rig poses, plus noise of a set size."""

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.geometry.kinematics import invert
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
from ivmp_core.simulation.observations import ObservationNoise, simulate_observations
from ivmp_core.simulation.scene import SceneParams, build_scene


@pytest.fixture(scope="module")
def setting():
    scene = build_scene(SceneParams())
    rig = default_rig("full")
    stations = plan_stations(scene, rig, PlanParams()).stations
    poses = {int(r["station_id"]): planned_pose(r) for _, r in stations.iterrows()}
    return scene, rig, poses


def test_noise_has_the_requested_size_and_truth_is_the_projection(setting) -> None:
    scene, rig, poses = setting
    sim = simulate_observations(scene, rig, poses, ObservationNoise(noise_px=0.05, seed=3))
    d = sim.observations[["u_px", "v_px"]].to_numpy() - sim.truth[["u_px", "v_px"]].to_numpy()
    assert d.std() == pytest.approx(0.05, rel=0.05)
    assert abs(d.mean()) < 0.005
    # The truth is the image of the 3D centre: reproject one target by hand.
    row = sim.truth.iloc[0]
    sid = int(sim.images.set_index("image_id").loc[row["image_id"], "station_id"])
    cam_from_world = rig.cam_from_rig("main") @ invert(poses[sid])
    k = int(np.flatnonzero(scene.target_id == row["target_id"])[0])
    from ivmp_core.geometry.camera_model import project

    uv, _ = project(scene.centre_mm[k : k + 1], cam_from_world, rig.main)
    assert np.allclose(uv[0], [row["u_px"], row["v_px"]], atol=1e-9)


def test_every_target_is_seen_many_times_and_codes_are_carried(setting) -> None:
    scene, rig, poses = setting
    sim = simulate_observations(scene, rig, poses)
    per_target = sim.truth.groupby("target_id").size()
    assert len(per_target) == len(scene.target_id) and per_target.min() >= 8
    coded = sim.observations["code_id"].notna().to_numpy()
    code_of = dict(zip(scene.target_id.tolist(), scene.code_id.tolist(), strict=True))
    expect = np.array([code_of[int(t)] for t in sim.truth["target_id"]])
    assert (sim.observations["code_id"][coded].to_numpy() == expect[coded]).all()
    assert (expect[~coded] == 0).all()
    assert len(sim.images) == 2 * len(poses)


def test_same_seed_same_observations_and_no_station_is_an_error(setting) -> None:
    scene, rig, poses = setting
    a = simulate_observations(scene, rig, poses, ObservationNoise(seed=5)).observations
    b = simulate_observations(scene, rig, poses, ObservationNoise(seed=5)).observations
    assert a.equals(b)
    with pytest.raises(InputError, match="no stations"):
        simulate_observations(scene, rig, {})
