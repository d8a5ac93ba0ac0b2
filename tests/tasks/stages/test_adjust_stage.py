"""Adjust stage on an observation-level simulation: agreed files, accuracy against truth, bars."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_reconstruct_stage import Upstream, run_reconstruct, simulated_upstream

from flows.inspection_config import InspectionConfig
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from tasks.stage import run_stage
from tasks.stages import adjust
from tasks.storage.covariance_table import read_points_covariance
from tasks.storage.schemas import (
    ADJUSTED_POSES,
    POINTS3D,
    POINTS3D_COVARIANCE_BLOCKS,
    QA,
    REJECTED_OBSERVATIONS,
    RESIDUALS,
    SCALE_BARS,
    TRACKS,
)


def _bars(up: Upstream) -> tuple[ScaleBarSpec, ...]:
    """The certificates the inspection config builds from the scene's bar definitions."""
    return InspectionConfig(scene=up.scene.params).scale_bars()


def _rigid_rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-axis RMSE of a after the best rigid (no scale) fit onto b."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    fitted = (a - ca) @ r.T + cb
    return np.sqrt(np.mean((fitted - b) ** 2, axis=0))


@pytest.fixture(scope="module")
def adjusted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Upstream, dict]:
    up = simulated_upstream(tmp_path_factory.mktemp("store"), seed=4)
    refs = {**up.refs, "reconstruct": run_reconstruct(up)}
    params = adjust.AdjustStageParams(adjust=AdjustParams(), scale_bars=_bars(up))
    res = run_stage(up.store, adjust.SPEC, params, refs, adjust._compute)
    return up, {**refs, "adjust": res.ref}


def test_adjust_stage_writes_the_agreed_files(adjusted: tuple[Upstream, dict]) -> None:
    up, refs = adjusted
    store, ref = up.store, refs["adjust"]
    points = store.read_table(ref, POINTS3D)
    for schema in (SCALE_BARS, RESIDUALS, REJECTED_OBSERVATIONS, ADJUSTED_POSES, QA):
        store.read_table(ref, schema)
    factored = read_points_covariance(
        ref.dir, lambda schema: store.read_table(ref, schema), list(points["target_id"])
    )
    assert isinstance(factored, FactoredCovariance)
    cov = factored.dense()
    assert cov.shape == (3 * len(points), 3 * len(points))
    np.testing.assert_allclose(np.sqrt(np.diag(cov))[0::3], points["sx_mm"], rtol=1e-9)
    blocks = store.read_table(ref, POINTS3D_COVARIANCE_BLOCKS)
    assert list(blocks["target_id"]) == list(points["target_id"])
    np.testing.assert_allclose(np.sqrt(blocks["cov_zz_mm2"]), points["sz_mm"], rtol=1e-9)
    np.testing.assert_allclose(blocks["cov_xy_mm2"], np.diag(cov, 1)[0::3], rtol=1e-9, atol=1e-15)
    summary = json.loads((Path(ref.dir) / "adjust_summary.json").read_text())
    assert summary["n_points"] == len(points) and "rig_used" in summary
    assert (Path(ref.dir) / "colmap" / "points3D.bin").is_file()
    # Panel targets only, every one of them (bar ends go to scale_bars.parquet).
    truth = up.scene.truth_targets()
    bar_ends = {t for b in _bars(up) for t in (b.target_id_a, b.target_id_b)}
    assert not bar_ends & set(points["target_id"])
    assert len(points) == len(truth)


def test_adjusted_points_match_the_truth(adjusted: tuple[Upstream, dict]) -> None:
    up, refs = adjusted
    store = up.store
    points = store.read_table(refs["adjust"], POINTS3D)
    tracks = store.read_table(refs["reconstruct"], TRACKS)
    true_id = up.truth["target_id"].astype(str).to_numpy()[tracks["obs_index"]]
    label_to_true = pd.Series(true_id, index=tracks["target_id"]).groupby(level=0).first()
    truth = up.scene.truth_targets().assign(target_id=lambda d: d["target_id"].astype(str))
    truth = truth.set_index("target_id")
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy()
    ref = truth.loc[label_to_true[points["target_id"]].to_numpy(), ["x_mm", "y_mm", "z_mm"]]
    rmse = _rigid_rmse(xyz, ref.to_numpy())
    # 0.015 px noise, ~2.5 m standoff: a few micrometres per axis.
    assert rmse.max() < 0.02, rmse
    sigma = points[["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    assert np.all(np.isfinite(sigma)) and np.all(sigma > 0)
    bars = store.read_table(refs["adjust"], SCALE_BARS)
    assert len(bars) == len(up.scene.bars) and bars["passed"].all()


def test_rerun_with_other_adjust_parameters_reuses_reconstruct(
    adjusted: tuple[Upstream, dict],
) -> None:
    up, refs = adjusted
    params = adjust.AdjustStageParams(adjust=AdjustParams(reject_k=6.0), scale_bars=_bars(up))
    inputs = {k: v for k, v in refs.items() if k != "adjust"}
    res = run_stage(up.store, adjust.SPEC, params, inputs, adjust._compute)
    assert not res.cached and res.ref.key != refs["adjust"].key
    same = run_stage(up.store, adjust.SPEC, params, inputs, adjust._compute)
    assert same.cached
