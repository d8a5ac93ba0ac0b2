"""The prediction under self-calibration (`calibrate.mode = "self"`): what it frees, its time."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.photogrammetry.network import INTRINSIC_NAMES
from ivmp_core.planning.design_search import poses_of
from ivmp_core.planning.network_design import PredictionParams, predict, predicted_network
from ivmp_core.planning.path_plan import PlanParams, plan_stations
from ivmp_core.planning.self_calibrated_covariance import bar_rows, self_calibrated_covariance
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.scene import SceneParams, build_scene


@pytest.fixture(scope="module")
def default_plan() -> tuple:
    scene = build_scene(SceneParams())
    rig = default_rig()
    return scene, rig, poses_of(plan_stations(scene, rig, PlanParams()).stations)


def test_self_calibrating_network_frees_the_rig(default_plan: tuple) -> None:
    scene, rig, poses = default_plan
    net, panel, keep = predicted_network(scene, rig, poses, PredictionParams().sigma, True)
    assert net.refine_sensor and net.free_intrinsics == (INTRINSIC_NAMES, INTRINSIC_NAMES)
    bars = bar_rows(scene, keep)
    assert len(bars) == len(scene.bars) == 2
    cov = self_calibrated_covariance(net, panel, bars)
    assert cov.shape == (3 * len(panel),) * 2
    assert np.all(np.linalg.eigvalsh(cov) > -1e-12 * np.abs(cov).max())
    # The panel's 6-parameter inner datum: no net translation of the points in any axis
    for k in range(3):
        shift = np.zeros(3 * len(panel))
        shift[k::3] = 1.0 / np.sqrt(len(panel))
        assert shift @ cov @ shift < 1e-9 * np.trace(cov) / len(panel)
    with pytest.raises(InputError, match="no scale bar"):
        self_calibrated_covariance(net, panel, [])


def test_self_mode_prediction_is_no_better_than_the_plate_campaign(default_plan: tuple) -> None:
    """Full resolution, the paper's plan: the rig's 24 parameters estimated from the network
    itself (no plate prior) leave the points' covariance larger than the plate-calibrated one
    (in-plane: 2.2x in x), while the normal sigmas, which the flatness depends on, stay about
    the same (0.98x): the flatness u of the two differs by less than the 200-draw Monte Carlo's
    own noise (about 6 %), so only a determined network is asserted for it."""
    scene, rig, poses = default_plan
    args = (scene, rig, poses)
    plate = predict(*args, PredictionParams(), PlateParams(), ViewParams())
    own = predict(*args, PredictionParams(calibration_mode="self"), PlateParams(), ViewParams())
    assert own.calibration_share == 0.0 < plate.calibration_share
    assert np.trace(own.covariance_mm2) > 2.0 * np.trace(plate.covariance_mm2)

    def rms_mm(p: object, axis: str) -> float:
        return float(np.sqrt(np.mean(p.points[axis] ** 2)))  # type: ignore[attr-defined]

    assert rms_mm(own, "sx_mm") > 1.5 * rms_mm(plate, "sx_mm")
    assert 0.9 * rms_mm(plate, "sz_mm") < rms_mm(own, "sz_mm") < 1.1 * rms_mm(plate, "sz_mm")
    assert 0.5 * plate.flatness_u_mm < own.flatness_u_mm < 2.0 * plate.flatness_u_mm
