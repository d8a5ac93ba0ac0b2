"""`bench/prediction.py --rendered STORE`: the plan's prediction against stored rendered demo runs.

Per run (see bench/prediction.py's docstring): the plan's predicted u, the adjustment's u and
the flatness error against the simulator's truth (the report's simulation check: truth only
scores); the prediction with the run's own calibration covariance (the network part) against
the adjustment; the expected plate-dot sigma against the calibrate stage's residual; then
extraction's sigma per dot size against the sigma model, over all runs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from flows.inspection_config import InspectionConfig, plan_params
from ivmp_core.planning.design_search import poses_of, replay_design
from ivmp_core.planning.network_design import plate_dot_sigma_px, predict
from ivmp_core.planning.observation_sigma import SigmaModel, centre_covariance
from ivmp_core.simulation.scene import build_scene
from tasks.storage.stage_outputs import read_rig_covariance
from tasks.storage.store import Store

SIZE_BINS_PX = (4.0, 5.0, 6.0, 8.0, 12.0, 20.0, 60.0)


def _sigma_ratio(pred: pd.DataFrame, p3: pd.DataFrame) -> np.ndarray:
    """Per-axis RMS predicted sigma / RMS adjusted sigma, points matched by position."""
    a = p3[["x_mm", "y_mm"]].to_numpy()
    b = pred[["x_mm", "y_mm"]].to_numpy()
    dist, k = cKDTree(b - b.mean(0)).query(a - a.mean(0))
    ok = dist < 50.0
    ps = pred.iloc[k[ok]][["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    rs = p3[ok][["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    return np.sqrt((ps**2).mean(0) / (rs**2).mean(0))


def _used_observations(store: Store, run: dict) -> pd.DataFrame:
    obs = pd.read_parquet(Path(store.ref_from_run(run, "extract").dir) / "observations.parquet")
    res = pd.read_parquet(Path(store.ref_from_run(run, "adjust").dir) / "residuals.parquet")
    return obs.iloc[res[res["used"]]["obs_index"].to_numpy()]


def sigma_model_table(used: pd.DataFrame, model: SigmaModel) -> None:
    """Information-equivalent sigma, model / extraction, per minor-diameter bin."""
    d = 2.0 * used["semi_minor_px"].to_numpy()
    _, cov = centre_covariance(
        used["semi_major_px"].to_numpy(),
        used["semi_minor_px"].to_numpy(),
        used["angle_deg"].to_numpy(),
        model,
    )
    c_e = np.stack(
        [[used["cov_uu_px2"], used["cov_uv_px2"]], [used["cov_uv_px2"], used["cov_vv_px2"]]]
    ).transpose(2, 0, 1)
    w_m = np.trace(np.linalg.inv(cov), axis1=1, axis2=2)
    w_e = np.trace(np.linalg.inv(c_e), axis1=1, axis2=2)
    print("\nsigma model vs extraction (information-equivalent sigma, model / extraction)")
    print("minor diameter px   observations   ratio")
    bins = list(zip(SIZE_BINS_PX[:-1], SIZE_BINS_PX[1:], strict=True))
    for lo, hi in [*bins, (SIZE_BINS_PX[0], SIZE_BINS_PX[-1])]:
        m = (d >= lo) & (d < hi)
        if m.any():
            ratio = np.sqrt(w_e[m].mean() / w_m[m].mean())
            print(f"{lo:5.1f} - {hi:5.1f}        {int(m.sum()):8d}      {ratio:6.3f}")
    print(
        f"(below {SIZE_BINS_PX[0]:.0f} px: {int((d < SIZE_BINS_PX[0]).sum())} observations the "
        "prediction leaves out, as its measurability rule does)"
    )


def score_store(root: str) -> None:
    store = Store(root)
    rows, used = [], []
    print(
        "seed  plan u    adjust u  error     | own-cal u  u/adjust  sigma x/y/z pred/adj"
        "  | plate px pred  calibrate"
    )
    for path in sorted(Path(root, "runs").glob("*/run.json")):
        run = json.loads(path.read_text())
        if run.get("status") != "complete" or "adjust" not in run["stages"]:
            continue
        cfg = InspectionConfig.model_validate(run["config"])
        p = plan_params(cfg)
        scene = build_scene(p.scene)
        plan, views, _ = replay_design(scene, p.rig, p.plan, p.views)
        poses = poses_of(plan.stations)
        stage = {n: Path(store.ref_from_run(run, n).dir) for n in run["stages"]}
        pred = predict(scene, p.rig, poses, p.predict, p.plate, views)
        own = predict(
            scene,
            p.rig,
            poses,
            p.predict,
            p.plate,
            views,
            calibration_cov=read_rig_covariance(stage["calibrate"]),
        )
        flat = json.loads((stage["flatness"] / "summary.json").read_text())
        report = json.loads((stage["report"] / "report.json").read_text())
        true = (report.get("simulation_check") or {}).get("true_flatness_mm")
        err = None if true is None else flat["flatness_estimate_mm"] - true
        rig = json.loads((stage["calibrate"] / "rig.json").read_text())
        p3 = pd.read_parquet(stage["adjust"] / "points3d.parquet")
        ratio = _sigma_ratio(own.points, p3)
        plate = plate_dot_sigma_px(p.rig, p.plate, views, p.predict)
        seed = cfg.acquire.seed
        rows.append((pred.flatness_u_mm, flat["flatness_u_mm"], err, own.flatness_u_mm))
        used.append(_used_observations(store, run))
        print(
            f"{seed:4d}  {pred.flatness_u_mm:.5f}  {flat['flatness_u_mm']:.5f}  "
            f"{'' if err is None else f'{err:+.5f}':8s}  | {own.flatness_u_mm:.5f}    "
            f"{own.flatness_u_mm / flat['flatness_u_mm']:5.2f}     "
            f"{' / '.join(f'{r:.2f}' for r in ratio)}      | {plate:.5f}       "
            f"{rig['rms_px'] / np.sqrt(2):.5f} (x {p.predict.plate_sigma_factor:.2f} honesty)"
        )
    if not rows:
        print(f"no complete demo run in {root}")
        return
    pred_u, adj_u, errs, own_u = (np.array([r[i] for r in rows], dtype=float) for i in range(4))
    print(
        f"\n{len(rows)} runs: mean plan u {pred_u.mean():.5f}, mean adjust u {adj_u.mean():.5f}, "
        f"own-calibration u / adjust u {np.mean(own_u / adj_u):.2f}"
    )
    ok = ~np.isnan(errs)
    if ok.sum() >= 2:
        sd = float(np.std(errs[ok], ddof=1))
        print(
            f"sd of the flatness error over {int(ok.sum())} runs {sd:.5f} mm: "
            f"plan u / sd {pred_u[ok].mean() / sd:.2f}, adjust u / sd {adj_u[ok].mean() / sd:.2f} "
            f"(a sd of {int(ok.sum())} runs is uncertain by +-{100 / np.sqrt(2 * (ok.sum() - 1)):.0f} %)"
        )
    sigma_model_table(pd.concat(used, ignore_index=True), SigmaModel())
