"""Self-calibration's start: intrinsics from nominal values, the rig's relative pose from stations."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ivmp_core.calibration.self_calibration import (
    SelfCalibrationParams,
    coded_correspondences,
    initial_intrinsics,
    relative_pose_from_stations,
)
from ivmp_core.errors import InputError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "photogrammetry"))
from recon_sim import simulate  # noqa: E402


def test_intrinsics_from_the_data_sets_nominal_values() -> None:
    # D5600: 23.5 mm sensor width, 6000 px; images downscaled 3x to 2000 px; 24 mm lens.
    p = SelfCalibrationParams(focal_length_mm=24.0, sensor_width_mm=23.5)
    cam = initial_intrinsics(2000, 1333, p)
    assert cam.fx_px == pytest.approx(24.0 / (23.5 / 2000))  # 2042.6 px
    assert (cam.cx_px, cam.cy_px) == (999.5, 666.0)
    by_pitch = initial_intrinsics(
        2000, 1333, SelfCalibrationParams(pixel_pitch_um=23.5 / 6000 * 1000, image_scale=1 / 3),
        exif_focal_mm=24.0,
    )  # fmt: skip
    assert by_pitch.fx_px == pytest.approx(cam.fx_px)
    with pytest.raises(InputError, match="EXIF has no focal length"):
        initial_intrinsics(2000, 1333, SelfCalibrationParams(sensor_width_mm=23.5))
    with pytest.raises(InputError, match="no sensor size"):
        initial_intrinsics(2000, 1333, SelfCalibrationParams(focal_length_mm=24.0))


def test_relative_pose_from_stations_recovers_the_true_rig() -> None:
    sim = simulate("default", perturb=True)  # the true rig differs from the nominal one
    pairs = coded_correspondences(sim.observations, sim.images)
    assert len(pairs) >= 10
    # Start from intrinsics 0.5 % off in focal length (a nominal 24 mm is never exact).
    main = sim.rig.main.model_copy(update={"fx_px": sim.rig.main.fx_px * 1.005})
    assistant = sim.rig.assistant.model_copy(update={"fy_px": sim.rig.assistant.fy_px * 0.995})
    params = SelfCalibrationParams(baseline_mm=float(np.linalg.norm(sim.rig.t_mm)))
    pose = relative_pose_from_stations(pairs, main, assistant, params)
    r_true, t_true = np.asarray(sim.rig.R), np.asarray(sim.rig.t_mm)
    angle = np.degrees(np.arccos(np.clip((np.trace(pose.R.T @ r_true) - 1) / 2, -1, 1)))
    direction = np.degrees(np.arccos(pose.t_mm @ t_true / np.linalg.norm(t_true) ** 2))
    assert angle < 0.2 and direction < 1.0, (angle, direction)  # a start for the adjustment
    # A planar field makes some stations' essential matrix ambiguous (degrees off): rejected.
    assert pose.kept.sum() >= 0.7 * len(pose.kept)
    assert np.all(pose.angles_deg[pose.kept] < 0.5)
    # One mispaired station (another station's assistant view) is rejected by the robust mean.
    ids = sorted(pairs)
    bad = dict(pairs)
    bad[ids[0]] = (pairs[ids[0]][0], pairs[ids[0]][1][::-1].copy())
    pose_bad = relative_pose_from_stations(bad, main, assistant, params)
    used = dict(zip(pose_bad.station_ids, pose_bad.kept, strict=True))
    assert not used.get(ids[0], False)
    angle_bad = np.degrees(np.arccos(np.clip((np.trace(pose_bad.R.T @ r_true) - 1) / 2, -1, 1)))
    assert angle_bad < 0.2


def test_too_few_stations_is_one_line() -> None:
    uv = np.random.default_rng(0).uniform(0, 1000, (4, 2))
    cam = initial_intrinsics(
        2000, 1333, SelfCalibrationParams(focal_length_mm=24, sensor_width_mm=23.5)
    )
    with pytest.raises(InputError, match="only 0 station"):
        relative_pose_from_stations({0: (uv, uv)}, cam, cam, SelfCalibrationParams())
