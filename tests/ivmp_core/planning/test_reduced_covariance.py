"""The pose-eliminated covariance equals the dense one; the faster design gives the same design."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.photogrammetry.covariance import network_covariance
from ivmp_core.planning.campaign_time import CampaignKinematics
from ivmp_core.planning.design_search import design_plan, poses_of
from ivmp_core.planning.network_design import (
    PredictionParams,
    expected_calibration_covariance,
    plate_dot_sigma_px,
    predicted_network,
)
from ivmp_core.planning.path_plan import PlanParams, plan_stations
from ivmp_core.planning.reduced_covariance import reduced_network_covariance
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.scene import SceneParams, build_scene


@pytest.fixture(scope="module")
def network() -> tuple:
    scene = build_scene(SceneParams())
    rig = default_rig()
    poses = poses_of(plan_stations(scene, rig, PlanParams()).stations)
    pp = PredictionParams()
    cal = expected_calibration_covariance(
        rig, PlateParams(), ViewParams(), plate_dot_sigma_px(rig, PlateParams(), ViewParams(), pp)
    )
    net, panel, _ = predicted_network(scene, rig, poses, pp.sigma)
    return net, panel, cal


@pytest.mark.parametrize("with_calibration", [False, True])
def test_reduced_equals_dense(network: tuple, with_calibration: bool) -> None:
    net, panel, cal = network
    used = np.arange(len(net.uv))
    cal = cal if with_calibration else None
    dense = network_covariance(net, used, panel, False, cal)
    fast = reduced_network_covariance(net, used, panel, False, cal)
    scale = np.abs(dense.points_mm2).max()
    assert np.abs(fast.points_mm2 - dense.points_mm2).max() < 1e-10 * scale
    assert fast.sigma0 == pytest.approx(dense.sigma0, rel=1e-12)
    assert (fast.redundancy, fast.datum_defect) == (dense.redundancy, dense.datum_defect)
    assert fast.calibration_share == pytest.approx(dense.calibration_share, rel=1e-10)
    assert (dense.calibration_share > 0.1) == with_calibration


def test_free_distortion_is_estimated_not_considered(network: tuple) -> None:
    """Distortion self-calibrated on the job (`PredictionParams.free_distortion`): its 10 terms
    are unknowns of the predicted network, the fast form still equals the dense one, the
    campaign's covariance is still considered for the other 14 calibration parameters, and
    the images' own part of the covariance grows by what estimating the terms costs."""
    scene = build_scene(SceneParams())
    rig = default_rig()
    poses = poses_of(plan_stations(scene, rig, PlanParams()).stations)
    net, panel, cal = network
    free, _, _ = predicted_network(scene, rig, poses, PredictionParams().sigma, False, True)
    assert free.n_params == net.n_params + 10
    used = np.arange(len(net.uv))
    dense = network_covariance(free, used, panel, False, cal)
    fast = reduced_network_covariance(free, used, panel, False, cal)
    scale = np.abs(dense.points_mm2).max()
    assert np.abs(fast.points_mm2 - dense.points_mm2).max() < 1e-10 * scale
    assert dense.sigma0 == pytest.approx(1.0, abs=1e-9)
    held = network_covariance(net, used, panel, False, cal)
    own, own_held = (np.trace(c.points_mm2) * (1 - c.calibration_share) for c in (dense, held))
    assert dense.calibration_share > 0.05 and own > 1.05 * own_held


def test_reduced_rejects_an_undetermined_frame(network: tuple) -> None:
    net, panel, _ = network
    keep = np.flatnonzero(net.frame != 3)
    few = np.concatenate([keep, np.flatnonzero(net.frame == 3)[:2]])  # frame 3 sees 2 points
    with pytest.raises(InputError, match="not determined"):
        reduced_network_covariance(net, np.sort(few), panel, False)


def test_design_is_unchanged_by_the_fast_ranking(monkeypatch: pytest.MonkeyPatch) -> None:
    """A small design (0.0035 mm on the default scene) ranked on the fast (pose-eliminated)
    covariance gives the same moves, u and campaign as ranked on the dense one: the fast form
    changes nothing, and the Monte Carlo runs on the same dense covariance. (One BLAS thread, as
    the plan stage runs it.)"""
    import ivmp_core.planning.design_search as search

    scene = build_scene(SceneParams())
    rig = default_rig()
    args = (ViewParams(), PlateParams(), CampaignKinematics(), PredictionParams())
    target = PlanParams(target_flatness_u_mm=0.0035)
    with threadpool_limits(limits=1, user_api="blas"):
        fast = design_plan(scene, rig, target, *args)
        dense_form = search.panel_covariance
        monkeypatch.setattr(
            search, "panel_covariance", lambda *a, **k: dense_form(*a, **{**k, "fast": False})
        )
        dense = design_plan(scene, rig, target, *args)
    assert fast.params.design_moves == dense.params.design_moves
    assert len(fast.params.design_moves) >= 1  # the default plan does not meet 0.0035 mm
    assert fast.flatness_u_mm == pytest.approx(dense.flatness_u_mm, rel=1e-9)
    assert fast.campaign_s == pytest.approx(dense.campaign_s, rel=1e-12)
