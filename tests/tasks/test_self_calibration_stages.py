"""The simulated run's starting rig for self-calibration: nominal lens and sensor, never truth."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.calibration.self_calibration import SelfCalibrationParams, initial_intrinsics
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from tasks.self_calibration import simulated_starting_rig


@pytest.mark.parametrize(("profile", "binning"), [("full", 1), ("quick", 4)])
def test_simulated_start_is_the_nominal_lens_on_the_sensor(profile: str, binning: int) -> None:
    true = default_rig(profile)
    rig, sources = simulated_starting_rig(true, SelfCalibrationParams())
    fx = 24.0 / (5.5e-3 * binning)
    for cam in ("main", "assistant"):
        c, t = rig.intrinsics(cam), true.intrinsics(cam)
        assert (c.width_px, c.height_px) == (t.width_px, t.height_px)
        assert c.fx_px == pytest.approx(fx) and c.fy_px == pytest.approx(fx)
        assert c.cx_px == (t.width_px - 1) / 2 and c.dist == (0.0,) * 5
        assert sources[cam]["focal_length_from"] == "nominal lens"
    # the simulator's assistant differs from the nominal lens (0.04 % focal, 6 px centre)
    assert abs(rig.assistant.fx_px - true.assistant.fx_px) > 0.3 / binning
    assert rig.t_mm == (-1000.0, 0.0, 0.0)  # a placeholder: reconstruct sets it from stations
    assert rig.R == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def test_config_keys_win_over_the_nominal_values() -> None:
    params = SelfCalibrationParams(focal_length_mm=25.0, sensor_width_mm=36.0)
    rig, sources = simulated_starting_rig(default_rig("quick"), params)
    assert rig.main.fx_px == pytest.approx(25.0 / 36.0 * 1644)
    assert sources["main"]["focal_length_from"] == "config"


def test_a_missing_focal_length_is_one_line() -> None:
    with pytest.raises(InputError, match="no focal length") as err:
        initial_intrinsics(1644, 1096, SelfCalibrationParams(), None, 36.0)
    assert "\n" not in str(err.value)


def test_the_first_pass_refines_the_nominal_rig_towards_the_simulators_lens() -> None:
    """From the nominal lens (no distortion) and the stations' relative pose, one
    self-calibrating pass finds the lens's distortion, and matching with its rig finds every
    target with no wrong correspondence (the loose first pass split some: 229 tracks for
    195 targets)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ivmp_core" / "photogrammetry"))
    from recon_sim import correspondence_errors, simulate

    from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
    from ivmp_core.photogrammetry.reconstruction import reconstruct
    from tasks.self_calibration import bootstrapped_rig, with_station_relative_pose

    sim = simulate(noise_px=0.02, seed=5)  # observation level, the default scene
    start, _ = simulated_starting_rig(sim.rig, SelfCalibrationParams())
    start, _ = with_station_relative_pose(
        start, sim.observations, sim.images, SelfCalibrationParams()
    )
    rig, record = bootstrapped_rig(start, sim.observations, sim.images, ReconstructParams())
    assert record["applied"], record
    for cam in ("main", "assistant"):
        got, true = rig.intrinsics(cam), sim.rig.intrinsics(cam)
        assert got.dist[0] == pytest.approx(true.dist[0], rel=0.05)
        # without bars this pass's focal length is weak (the adjust stage observes them)
        assert abs(got.fx_px - true.fx_px) < 0.002 * true.fx_px
    again = reconstruct(sim.observations, sim.images, rig, ReconstructParams())
    wrong = correspondence_errors(again.tracks, sim)
    assert wrong == {"wrong_code": 0, "mixed_tracks": 0, "split_targets": 0, "missing_targets": 0}
    assert np.linalg.norm(rig.t_mm) == pytest.approx(np.linalg.norm(start.t_mm))
