"""Observation-level acquire and calibrate (`ivmp demo --simulate observations`), then the
photogrammetry stages on them: no image files, the label, truth in acquire only, honest sigmas."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from ivmp_core.planning.path_plan import PlanParams
from ivmp_core.simulation.calibration_views import ViewParams
from ivmp_core.simulation.scene import SceneParams, build_scene
from tasks.stage import run_stage
from tasks.stages import adjust, observe, plan, reconstruct
from tasks.storage.schemas import IMAGES, OBSERVATIONS, POINTS3D, TRUTH_TARGETS
from tasks.storage.store import Store

SCENE = SceneParams.model_validate(
    {
        "antenna": {"length_mm": 4000, "width_mm": 1500},
        "targets": {"count": 80, "coded_count": 24},
        "scale_bars": {"length_mm": 600},
    }
)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Store, dict]:
    store = Store(tmp_path_factory.mktemp("store"))
    rig = default_rig()
    refs = {}
    p = plan.PlanStageParams(scene=SCENE, rig=rig, plan=PlanParams())
    refs["plan"] = run_stage(store, plan.SPEC, p, {}, plan._compute).ref
    acq = observe.ObservationAcquireParams(seed=3)
    refs["acquire"] = run_stage(
        store, observe.ACQUIRE_SPEC, acq, {"plan": refs["plan"]}, observe._acquire
    ).ref
    cal = observe.ObservationCalibrateParams(cameras=rig, views=ViewParams(seed=3), seed=3)
    refs["calibrate"] = run_stage(store, observe.CALIBRATE_SPEC, cal, {}, observe._calibrate).ref
    up = {k: refs[k] for k in ("acquire", "calibrate")}
    refs["reconstruct"] = run_stage(
        store, reconstruct.SPEC, ReconstructParams(), up, reconstruct._compute
    ).ref
    bars = tuple(
        ScaleBarSpec(
            bar_id=b.bar_id,
            target_id_a=str(b.target_id_a),
            target_id_b=str(b.target_id_b),
            certified_length_mm=b.certified_length_mm,
        )
        for b in build_scene(SCENE).bars
    )
    params = adjust.AdjustStageParams(adjust=AdjustParams(), scale_bars=bars)
    refs["adjust"] = run_stage(
        store, adjust.SPEC, params, {**up, "reconstruct": refs["reconstruct"]}, adjust._compute
    ).ref
    return store, refs


def test_acquire_writes_observations_and_label_but_no_images(run: tuple[Store, dict]) -> None:
    store, refs = run
    folder = Path(refs["acquire"].dir)
    images = store.read_table(refs["acquire"], IMAGES)
    assert len(images) > 0 and (images["path"] == "").all()
    assert not (folder / "images").exists()
    obs = store.read_table(refs["acquire"], OBSERVATIONS)
    assert set(obs["image_id"]) <= set(images["image_id"])
    label = observe.stage_label(folder)
    assert label is not None and label["simulation"] == "observations"
    assert label["n_observations"] == len(obs)
    # Truth lives in the acquire stage only; the processing stages never hold it.
    assert (folder / "truth_targets.parquet").is_file()
    for stage in ("calibrate", "reconstruct", "adjust"):
        assert not list(Path(refs[stage].dir).glob("truth_*"))
    rig = json.loads((Path(refs["calibrate"].dir) / "rig.json").read_text())
    assert "observation level" in rig["source"]
    assert rig["main"]["fx"] != default_rig().main.fx_px  # calibrated, not the true camera


def test_adjusted_points_are_accurate_and_sigmas_honest(run: tuple[Store, dict]) -> None:
    store, refs = run
    points = store.read_table(refs["adjust"], POINTS3D)
    truth = store.read_table(refs["acquire"], TRUTH_TARGETS).set_index("target_id")
    coded = points[~points["target_id"].str.startswith("u")]  # coded: the code is the ID
    est = coded[["x_mm", "y_mm", "z_mm"]].to_numpy()
    true = truth.loc[coded["target_id"], ["x_mm", "y_mm", "z_mm"]].to_numpy()
    # Best-fit rigid transform (the antenna datum is not the world frame).
    ce, ct = est.mean(axis=0), true.mean(axis=0)
    u, _, vt = np.linalg.svd((est - ce).T @ (true - ct))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    err = (est - ce) @ r.T + ct - true
    rmse = np.sqrt((err**2).mean(axis=0))
    assert (rmse < 0.02).all(), rmse
    sig = coded[["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    ratio = np.sqrt(((err / sig) ** 2).mean(axis=0))
    assert np.all((ratio > 0.5) & (ratio < 1.6)), ratio


def test_flatness_u_re_derives_from_the_stored_factored_covariance(run: tuple[Store, dict]) -> None:
    """What `ivmp audit --recompute` does: the stored factors give the stored u exactly."""
    from ivmp_core.flatness.evaluation import FlatnessParams
    from ivmp_core.flatness.uncertainty import UncertaintyParams
    from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
    from tasks.flatness_uncertainty import points_uncertainty
    from tasks.stages import flatness
    from tasks.storage.covariance_table import read_points_covariance

    store, refs = run
    params = FlatnessParams(method="exact", uncertainty=UncertaintyParams(draws=200, seed=5))
    ref = run_stage(store, flatness.SPEC, params, {"adjust": refs["adjust"]}, flatness._compute).ref
    stored = json.loads((Path(ref.dir) / "summary.json").read_text())
    points = store.read_table(refs["adjust"], POINTS3D)
    ids = points["target_id"].astype(str).tolist()
    cov = read_points_covariance(
        refs["adjust"].dir, lambda schema: store.read_table(refs["adjust"], schema), ids
    )
    assert isinstance(cov, FactoredCovariance)
    again = points_uncertainty(points, params, cov)
    assert again is not None and again.get().u_mm == stored["flatness_u_mm"]
    assert stored["uncertainty"]["source"] == "covariance"
