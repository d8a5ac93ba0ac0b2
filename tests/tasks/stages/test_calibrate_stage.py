"""Calibrate stage: a simulated plate campaign recovers the simulator's cameras; calibration files.

The simulated campaign runs at the quick (4 x 4 binned) camera with few views to stay fast; the
truth rig appears only here, to check what the stage produced.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.simulation.calibration_views import (
    PlateParams,
    ViewParams,
    campaign_exposure,
    plate_views,
    render_plate_view,
)
from ivmp_core.simulation.imaging import RenderParams
from tasks.stage import run_stage
from tasks.stages import calibrate
from tasks.storage import stage_outputs
from tasks.storage.schemas import CALIBRATION_QUALITY, CALIBRATION_VIEWS
from tasks.storage.store import Store

TRUE_RIG = default_rig("quick")


def _campaign(n_views: int = 8) -> calibrate.CalibrateStageParams:
    config = calibrate.CalibrateParams(views=ViewParams(n_views=n_views))
    return calibrate.stage_params(config, TRUE_RIG, RenderParams(), seed=1, simulated=True)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Store, Path]:
    store = Store(tmp_path_factory.mktemp("store"))
    res = run_stage(store, calibrate.SPEC, _campaign(), {}, calibrate._compute)
    return store, Path(res.ref.dir)


def test_views_are_tilted_spread_and_seen_whole() -> None:
    views = plate_views(TRUE_RIG, PlateParams(), ViewParams(n_views=16, seed=3))
    tilts = np.array([v.tilt_deg for v in views])
    dist = np.array([v.distance_mm for v in views])
    assert len(views) == 16
    assert tilts.max() > 20 and np.median(tilts) > 15
    assert 2000 < dist.min() and dist.max() < 4100
    # Spread over the field: the plate centres' directions differ by more than 20 deg.
    dirs = np.array([np.linalg.inv(v.world_from_rig)[:3, 3] for v in views])
    assert len({tuple(np.round(d, 6)) for d in dirs}) == 16


def test_campaign_is_exposed_so_that_no_dot_clips() -> None:
    """The panel's exposure clips the plate's nearest square-on dots; the campaign's exposure
    (an operator's choice, `campaign_exposure`) brings the brightest pixel under the full well
    without making the plate dim, and a campaign that does not clip keeps its exposure."""
    rig = default_rig("full")
    plate = PlateParams()
    views = plate_views(rig, plate, ViewParams(n_views=16))
    near = min(range(16), key=lambda k: views[k].distance_mm)
    panel = RenderParams(noise=False)
    clipped = render_plate_view(rig, plate, views[near], panel, 0)["main"]
    assert (clipped == 255).sum() > 1000
    exposed = campaign_exposure(rig, plate, views, panel, 0.8)
    assert exposed.retro_e < panel.retro_e and exposed.panel_e / exposed.retro_e == pytest.approx(
        panel.panel_e / panel.retro_e
    )
    image = render_plate_view(rig, plate, views[near], exposed, 0)["main"]
    assert (image == 255).sum() == 0 and image.max() > 0.5 * 255
    dim = panel.model_copy(update={"retro_e": 1000.0})
    assert campaign_exposure(rig, plate, views, dim, 0.8) == dim


def test_simulated_campaign_recovers_the_cameras(simulated: tuple[Store, Path]) -> None:
    store, stage = simulated
    rig = stage_outputs.read_rig(stage)
    for cam in ("main", "assistant"):
        got, true = rig.intrinsics(cam), TRUE_RIG.intrinsics(cam)
        assert (got.width_px, got.height_px) == (true.width_px, true.height_px)
        # 1091 px focal length: 0.1 px is 1e-4; the principal point is the weakest parameter.
        assert abs(got.fx_px - true.fx_px) < 0.15 and abs(got.fy_px - true.fy_px) < 0.15
        assert abs(got.cx_px - true.cx_px) < 0.4 and abs(got.cy_px - true.cy_px) < 0.4
        assert abs(got.dist[0] - true.dist[0]) < 2e-3
    t_err = np.asarray(rig.t_mm) - np.asarray(TRUE_RIG.t_mm)
    assert np.linalg.norm(t_err) < 0.3, t_err
    dr = cv2.Rodrigues(np.asarray(rig.R) @ np.asarray(TRUE_RIG.R).T)[0]
    assert np.degrees(np.linalg.norm(dr)) < 0.01
    quality = pd.read_parquet(stage / "calibration_quality.parquet")
    rms = quality.query("parameter == 'rms'")["value"].item()
    assert 0.002 < rms < 0.05  # the panel images' noise level, not a perfect fit
    fx_sigma = quality.query("camera == 'main' and parameter == 'fx'")["sigma"].item()
    assert 0 < fx_sigma < 0.2
    views = store.read_table(store.lookup("calibrate", stage.name), CALIBRATION_VIEWS)  # type: ignore[arg-type]
    assert len(views) == 8 and views["used"].sum() >= 5
    assert set(quality.columns) == set(CALIBRATION_QUALITY.column_names)


def test_calibration_file_round_trip_and_key(simulated: tuple[Store, Path], tmp_path: Path) -> None:
    store, stage = simulated
    # What `ivmp calibrate --json` prints: image_size_px instead of width_px/height_px.
    obj = json.loads((stage / "rig.json").read_text())
    for cam in ("main", "assistant"):
        c = obj[cam]
        c["image_size_px"] = [c.pop("width_px"), c.pop("height_px")]
    path = tmp_path / "rig_cal.json"
    path.write_text(json.dumps(obj))
    params = calibrate.stage_params(
        calibrate.CalibrateParams(rig_file=str(path)), TRUE_RIG, RenderParams(), 1, False
    )
    res = run_stage(store, calibrate.SPEC, params, {}, calibrate._compute)
    assert stage_outputs.read_rig(res.ref.dir) == stage_outputs.read_rig(stage)
    assert (Path(res.ref.dir) / "source_rig.json").read_bytes() == path.read_bytes()
    # The key covers the content: another file content -> another stage key.
    obj["rms_px"] = 0.5
    path.write_text(json.dumps(obj))
    params2 = calibrate.stage_params(
        calibrate.CalibrateParams(rig_file=str(path)), TRUE_RIG, RenderParams(), 1, False
    )
    assert params2.rig_file_sha256 != params.rig_file_sha256


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("x, y, z\n1, 2, 3\n", "not JSON"),
        ('{"points": []}', "not a rig calibration"),
        (
            '{"main": {"fx": 1}, "assistant": {}, "assistant_from_main": '
            '{"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t_mm": [-1000, 0, 0]}}',
            "camera 'main'",
        ),
        ('{"main": {}, "assistant": {}, "assistant_from_main": {"R": 1}}', "R \\(3 x 3"),
    ],
)
def test_a_file_that_is_no_calibration_is_one_line(
    tmp_path: Path, content: str, message: str
) -> None:
    path = tmp_path / "cal.json"
    path.write_text(content)
    params = calibrate.stage_params(
        calibrate.CalibrateParams(rig_file=str(path)), TRUE_RIG, RenderParams(), 1, False
    )
    store = Store(tmp_path / "store")
    with pytest.raises(InputError, match=message) as err:
        run_stage(store, calibrate.SPEC, params, {}, calibrate._compute)
    assert "\n" not in str(err.value)
    assert not list((tmp_path / "store" / "stages" / "calibrate").glob("[0-9a-f]*"))


def test_real_images_without_a_calibration_file_are_refused() -> None:
    with pytest.raises(InputError, match="calibrate.rig_file"):
        calibrate.stage_params(calibrate.CalibrateParams(), TRUE_RIG, RenderParams(), 0, False)
    with pytest.raises(InputError, match="file not found"):
        calibrate.stage_params(
            calibrate.CalibrateParams(rig_file="/nonexistent/rig.json"),
            TRUE_RIG,
            RenderParams(),
            0,
            False,
        )


def _file_run(store: Store, tmp_path: Path, obj: dict) -> Path:
    path = tmp_path / "rig_cal.json"
    path.write_text(json.dumps(obj))
    params = calibrate.stage_params(
        calibrate.CalibrateParams(rig_file=str(path)), TRUE_RIG, RenderParams(), 1, False
    )
    return Path(run_stage(store, calibrate.SPEC, params, {}, calibrate._compute).ref.dir)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("pixel_convention", "corner of the first pixel = (0, 0)", "pixel_convention .* not impl"),
        ("distortion_model", "OpenCV fisheye k1, k2, k3, k4", "distortion_model .* not impl"),
        ("covariance", {"parameters": ["fx"], "matrix": [[1.0]]}, "covariance needs 'parameters'"),
    ],
)
def test_a_foreign_convention_model_or_covariance_is_refused(
    simulated: tuple[Store, Path], tmp_path: Path, key: str, value: object, message: str
) -> None:
    obj = json.loads((simulated[1] / "rig.json").read_text())
    obj[key] = value
    store = Store(tmp_path / "store")
    with pytest.raises(InputError, match=message) as err:
        _file_run(store, tmp_path, obj)
    assert "rig_cal.json" in str(err.value) and "\n" not in str(err.value)
    assert not list((tmp_path / "store" / "stages" / "calibrate").glob("[0-9a-f]*"))


def test_a_covariance_that_is_not_psd_is_refused_by_calibrate(
    simulated: tuple[Store, Path], tmp_path: Path
) -> None:
    obj = json.loads((simulated[1] / "rig.json").read_text())
    cov = np.asarray(obj["covariance"]["matrix"])
    assert np.linalg.eigvalsh(cov)[0] >= 0  # the calibration's own covariance is valid
    # A correlation above 1 between two parameters: symmetric, each variance positive, not PSD.
    i, j = 0, 1
    cov[i, j] = cov[j, i] = 1.5 * np.sqrt(cov[i, i] * cov[j, j])
    obj["covariance"]["matrix"] = cov.tolist()
    with pytest.raises(InputError, match="rig_cal.json: covariance .*positive semi-definite"):
        _file_run(Store(tmp_path / "store"), tmp_path, obj)
    # Through the stage task's wrapper the message names the stage as well.
    params = calibrate.stage_params(
        calibrate.CalibrateParams(rig_file=str(tmp_path / "rig_cal.json")),
        TRUE_RIG,
        RenderParams(),
        1,
        False,
    )
    from tasks.stage import run_stage_naming_errors

    with pytest.raises(InputError, match="^stage calibrate: calibrate.rig_file .*rig_cal.json"):
        run_stage_naming_errors(
            Store(tmp_path / "store"), calibrate.SPEC, params, {}, calibrate._compute
        )


def test_a_file_without_covariance_records_the_uncertainty_as_absent(
    simulated: tuple[Store, Path], tmp_path: Path
) -> None:
    store, stage = simulated
    assert json.loads((stage / "rig.json").read_text())["calibration_uncertainty"] == "present"
    obj = json.loads((stage / "rig.json").read_text())
    del obj["covariance"], obj["pixel_convention"]
    out = json.loads((_file_run(store, tmp_path, obj) / "rig.json").read_text())
    assert out["calibration_uncertainty"] == "absent"
    assert out["conventions_assumed"] == ["pixel_convention"]
    # "center" spelled the American way is the same convention.
    obj["pixel_convention"] = "Center of the first (top-left) pixel = (0, 0); u right, v down"
    assert (
        json.loads((_file_run(store, tmp_path, obj) / "rig.json").read_text())[
            "calibration_uncertainty"
        ]
        == "absent"
    )


def test_a_rig_value_out_of_range_is_one_line_naming_the_field(
    simulated: tuple[Store, Path], tmp_path: Path
) -> None:
    obj = json.loads((simulated[1] / "rig.json").read_text())
    obj["main"]["fx"] = -5.0
    with pytest.raises(InputError) as err:
        _file_run(Store(tmp_path / "store"), tmp_path, obj)
    msg = str(err.value)
    assert msg.endswith("rig_cal.json: camera 'main': fx_px: Input should be greater than 0")
    assert "\n" not in msg and "pydantic" not in msg and "http" not in msg


def test_self_mode_on_a_simulated_run_skips_the_plate_and_starts_from_the_nominal_lens(
    tmp_path: Path,
) -> None:
    from tasks.self_calibration import SELF_FILE, self_calibration_of

    config = calibrate.CalibrateParams(mode="self")
    params = calibrate.stage_params(config, TRUE_RIG, RenderParams(), seed=1, simulated=True)
    assert params.campaign is None and params.rig_file is None and params.self_rig is not None
    store = Store(tmp_path / "store")
    out = Path(run_stage(store, calibrate.SPEC, params, {}, calibrate._compute).ref.dir)
    rig = stage_outputs.read_rig(out)
    nominal_fx = 24.0 / (5.5e-3 * 4)  # 24 mm lens, 5.5 um pixels binned 4 x 4
    for cam in ("main", "assistant"):
        c = rig.intrinsics(cam)
        assert c.fx_px == pytest.approx(nominal_fx) and c.fy_px == pytest.approx(nominal_fx)
        assert (c.cx_px, c.cy_px) == ((c.width_px - 1) / 2, (c.height_px - 1) / 2)
        assert c.dist == (0.0,) * 5  # nothing of the simulator's lens distortion
    assert rig.assistant.fx_px != TRUE_RIG.assistant.fx_px  # not the true (calibrated) value
    assert self_calibration_of(out) is not None and (out / SELF_FILE).is_file()
    assert pd.read_parquet(out / "calibration_views.parquet").empty  # no plate was rendered


def test_self_mode_without_photographs_or_a_simulation_is_one_line() -> None:
    with pytest.raises(InputError, match="calibrate.mode=self needs photographs") as err:
        calibrate.stage_params(
            calibrate.CalibrateParams(mode="self"), TRUE_RIG, RenderParams(), 0, False
        )
    assert "\n" not in str(err.value)
