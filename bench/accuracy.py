"""Accuracy of the photogrammetry (issue 9): observation-level Monte Carlo through the real chain.

Each run simulates the targets' image points (`simulate_observations`, no rendering) with
Gaussian centre noise of extraction's full-resolution RMSE (0.014 px, `bench/extract.py`), then
runs RECON's `reconstruct` (coded registration, uncoded matching) and our `adjust`. Nothing of
the truth enters the chain; truth only scores it:

- 3D RMSE per axis after a rigid (no scale) least-squares alignment of the truth onto the
  result, in the antenna datum (x along the panel, y across it in its plane, z its normal),
  against the paper's 0.040 / 0.366 / 0.026 mm (its X / Y / Z; we take its Y, the largest, as
  the depth direction, i.e. our z, and its Z as our y);
- scale error (ppm) from a similarity fit; flatness error = exact minimum zone of the result
  minus that of the true panel targets (`ivmp_core.flatness.evaluation`);
- reported sigma / actual RMSE per axis; wrong correspondences against the truth image points.

Variants side by side: rig-constrained calibrated (the paper's), independent poses per image
(pycolmap BA with its 7-DoF two-camera gauge, scale from the bars), self-calibration (focal,
principal point, distortion), and the rig's relative pose refined (scale from the bars).
"Five seeds" varies image noise, the true station poses (platform positioning errors) and the
calibration errors. `--rendered RUN_ID` scores a stored full-resolution run instead.

Usage: .venv/bin/python bench/accuracy.py [--runs 20] [--quick] [--rendered RUN_ID --store DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness  # noqa: E402
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty  # noqa: E402
from ivmp_core.geometry.camera_model import Rig, default_rig  # noqa: E402
from ivmp_core.geometry.kinematics import rotation_from_rotvec  # noqa: E402
from ivmp_core.photogrammetry.adjust_params import AdjustParams  # noqa: E402
from ivmp_core.photogrammetry.bundle_adjustment import adjust  # noqa: E402
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams  # noqa: E402
from ivmp_core.photogrammetry.reconstruction import reconstruct  # noqa: E402
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec  # noqa: E402
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose  # noqa: E402
from ivmp_core.simulation.deformation import DeformationParams  # noqa: E402
from ivmp_core.simulation.observations import ObservationNoise, simulate_observations  # noqa: E402
from ivmp_core.simulation.scene import (  # noqa: E402
    AntennaParams,
    SceneParams,
    TargetParams,
    build_scene,
)

NOISE_PX = 0.014
CAL_NOISE_PX = 0.02  # plate dots (28 mm, ~40 px): assumed like the panel's small targets
PAPER_RMSE_MM = np.array([0.040, 0.026, 0.366])  # paper X, Z, Y -> our x, y, z (see docstring)
POSE_ERR_MM, POSE_ERR_DEG = 2.0, 0.05  # platform positioning (1 sigma per axis), assumed spec
SECOND = SceneParams(
    antenna=AntennaParams(length_mm=6000.0, width_mm=2000.0),
    targets=TargetParams(count=130, coded_count=30),
    deformation=DeformationParams(kind="waves", amplitude_mm=0.5, wavelength_mm=1800.0),
    seed=7,
)
FLAT = FlatnessParams(method="exact")
MC_FLAT = UncertaintyParams(draws=200, seed=0)  # bias correction as the flatness stage does it


@dataclass
class Truth:
    rig: Rig
    obs: pd.DataFrame
    images: pd.DataFrame
    truth_uv: np.ndarray
    truth_id: np.ndarray  # (n,) true target id per observation row
    xyz: dict[int, np.ndarray]  # true centre per target id
    panel_ids: list[int]
    bars: list[ScaleBarSpec]
    flatness_mm: float


def simulate(
    scene_p: SceneParams,
    seed: int,
    pose_errors: bool,
    centres: str = "image",
    stations: pd.DataFrame | None = None,
    rig: Rig | None = None,
) -> Truth:
    """The scene observed from its planned stations (perturbed by positioning errors);
    ``centres``: `ObservationNoise.centres` ("projected": no perspective eccentricity);
    ``stations``: a STATIONS table (default: the paper's plan); ``rig``: the true rig
    (default: `default_rig`)."""
    scene = build_scene(scene_p)
    rig = rig or default_rig()
    if stations is None:
        stations = plan_stations(scene, rig, PlanParams()).stations
    rng = np.random.default_rng(1000 + seed)
    poses = {}
    for _, row in stations.iterrows():
        w = planned_pose(row)
        if pose_errors:
            d = np.eye(4)
            d[:3, :3] = rotation_from_rotvec(rng.normal(0, np.radians(POSE_ERR_DEG), 3))
            d[:3, 3] = rng.normal(0, POSE_ERR_MM, 3)
            w = w @ d
        poses[int(row["station_id"])] = w
    noise = ObservationNoise(noise_px=NOISE_PX, seed=seed, centres=centres)  # type: ignore[arg-type]
    sim = simulate_observations(scene, rig, poses, noise)
    panel = scene.kind == "panel"
    bars = [
        ScaleBarSpec(
            bar_id=b.bar_id,
            target_id_a=str(b.target_id_a),
            target_id_b=str(b.target_id_b),
            certified_length_mm=b.certified_length_mm,
        )
        for b in scene.bars
    ]
    return Truth(
        rig,
        sim.observations,
        sim.images,
        sim.truth[["measured_u_px", "measured_v_px"]].to_numpy(),
        sim.truth["target_id"].to_numpy(),
        dict(zip(scene.target_id.tolist(), scene.centre_mm, strict=True)),
        scene.target_id[panel].tolist(),
        bars,
        evaluate_flatness(scene.centre_mm[panel], FLAT).flatness_mm,
    )


def noisy(t: Truth, seed: int) -> pd.DataFrame:
    obs = t.obs.copy()
    obs[["u_px", "v_px"]] = t.truth_uv + np.random.default_rng(seed).normal(
        0, NOISE_PX, t.truth_uv.shape
    )
    obs["sigma_px"] = NOISE_PX
    return obs


def calibration(
    rig: Rig,
    seed: int | None,
    views: Any = None,
    plate: Any = None,
    noise_px: float = CAL_NOISE_PX,
) -> tuple[Rig, np.ndarray | None]:
    """The rig a plate campaign gives and its (24, 24) covariance (None: the true rig,
    "calibrated exactly", no covariance).

    Observation level, like the rest of this bench: the calibrate stage's plate presentations
    (`plate_views`, 16 views of the 13 x 9 dot plate at 2.2-3.2 m), the dot centres projected with
    the true cameras plus `CAL_NOISE_PX` noise, then `calibrate_rig_from_views` as the stage runs
    it (OpenCV mono + stereo, k3 estimated). ``views`` / ``plate``: another campaign (its
    `ViewParams`, whose seed is replaced by ``seed``, and `PlateParams`); ``noise_px``: the dot
    centres' noise."""
    if seed is None:
        return rig, None
    from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
    from ivmp_core.simulation.plate_observations import calibrate_projected_plates

    views = (views or ViewParams()).model_copy(update={"seed": seed})
    cal, _ = calibrate_projected_plates(rig, plate or PlateParams(), views, seed, noise_px)
    cams = {}
    for cam, c in (("main", cal.main), ("assistant", cal.assistant)):
        k = c.camera_matrix
        cams[cam] = rig.intrinsics(cam).model_copy(
            update={
                "fx_px": float(k[0, 0]),
                "fy_px": float(k[1, 1]),
                "cx_px": float(k[0, 2]),
                "cy_px": float(k[1, 2]),
                "dist": tuple(float(v) for v in c.dist),
            }
        )
    out = Rig(
        main=cams["main"],
        assistant=cams["assistant"],
        R=tuple(tuple(float(v) for v in r) for r in cal.rotation),  # type: ignore[arg-type]
        t_mm=tuple(float(v) for v in cal.t_mm),  # type: ignore[arg-type]
    )
    return out, cal.covariance


def calibration_errors(true: Rig, cal: Rig) -> str:
    """One line: the calibration's errors against the true rig."""
    d = cal.assistant_from_main @ np.linalg.inv(true.assistant_from_main)
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))) * 3600
    base = (np.linalg.norm(cal.t_mm) / np.linalg.norm(true.t_mm) - 1) * 1e6
    f = [cal.intrinsics(c).fx_px - true.intrinsics(c).fx_px for c in ("main", "assistant")]
    cx = [cal.intrinsics(c).cx_px - true.intrinsics(c).cx_px for c in ("main", "assistant")]
    return (
        f"baseline length {base:+.1f} ppm, relative rotation {ang:.2f} arcsec, "
        f"fx {f[0]:+.3f} / {f[1]:+.3f} px, cx {cx[0]:+.3f} / {cx[1]:+.3f} px (main / assistant)"
    )


def _align(p: np.ndarray, q: np.ndarray, scale: bool) -> tuple[np.ndarray, float]:
    """``p`` mapped onto ``q`` by least squares (rigid, or similarity): (mapped, scale)."""
    cp, cq = p.mean(0), q.mean(0)
    u, s, vt = np.linalg.svd((p - cp).T @ (q - cq))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = (u @ d @ vt).T
    k = float(np.trace(np.diag(s) @ d) / ((p - cp) ** 2).sum()) if scale else 1.0
    return k * (p - cp) @ rot.T + cq, k


@dataclass
class Score:
    rmse: np.ndarray  # (3,) per axis, mm (errors pooled over runs later: keep errors)
    err: np.ndarray  # (N, 3)
    sig: np.ndarray  # (N, 3)
    scale_ppm: float
    flat_err_mm: float
    wrong: int
    missing: int
    seconds: float
    bars_ok: bool
    flat_corr_err_mm: float = float("nan")  # bias-corrected (UNCERT's Monte Carlo) - truth
    flat_u_mm: float = float("nan")


def score(
    t: Truth,
    tracks: pd.DataFrame,
    points3d: pd.DataFrame,
    seconds: float,
    bars_ok: bool,
    cov: np.ndarray | None = None,
) -> Score:
    """Map result labels to true targets by their tracks' truth (majority), then compare."""
    truth_of = pd.Series(t.truth_id[tracks["obs_index"].to_numpy()], index=tracks.index)
    major = truth_of.groupby(tracks["target_id"].astype(str)).agg(lambda s: s.mode().iloc[0])
    wrong = int(
        (truth_of.to_numpy() != major.loc[tracks["target_id"].astype(str)].to_numpy()).sum()
    )
    ids = major.loc[points3d["target_id"]].to_numpy()
    true = np.stack([t.xyz[int(i)] for i in ids])
    est = points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()
    aligned, _ = _align(true, est, scale=False)
    err = est - aligned
    _, k = _align(est, true, scale=True)
    flat = evaluate_flatness(est, FLAT).flatness_mm - t.flatness_mm
    corr = u = float("nan")
    if cov is not None and np.isfinite(cov).all():
        fu = flatness_uncertainty(est, MC_FLAT, covariance_mm2=cov).get("all", "exact")
        corr, u = fu.corrected_mm - t.flatness_mm, fu.u_mm
    return Score(
        np.sqrt((err**2).mean(0)),
        err,
        points3d[["sx_mm", "sy_mm", "sz_mm"]].to_numpy(),
        (k - 1.0) * 1e6 * -1.0,  # estimate's scale relative to truth
        flat,
        wrong,
        len(set(t.panel_ids)) - len(set(ids)),
        seconds,
        bars_ok,
        corr,
        u,
    )


def chain(
    t: Truth,
    obs: pd.DataFrame,
    rig: Rig,
    params: AdjustParams,
    bias: bool = True,
    rig_cov: np.ndarray | None = None,
) -> tuple[Score, object]:
    """reconstruct + adjust, scored; ``bias``: also the flatness stage's bias correction
    (Monte Carlo from the covariance, ~10 s: only for the first runs of a case)."""
    t0 = time.perf_counter()
    rec = reconstruct(obs, t.images, rig, ReconstructParams())
    r = adjust(obs, t.images, rig, rec.poses, rec.tracks, rec.points, t.bars, params, rig_cov)
    sec = time.perf_counter() - t0
    ok = bool(r.scale_bars["passed"].all())
    cov = r.covariance_mm2 if bias else None
    return score(t, rec.tracks, r.points3d, sec, ok, cov), (rec, r)


def independent_ba(t: Truth, obs: pd.DataFrame, rig: Rig, rec: object) -> Score:
    """Every image its own pose (no rig constraint), pycolmap's 7-DoF gauge, scale from bars."""
    import pycolmap

    from ivmp_core.photogrammetry.colmap_model import build_model
    from ivmp_core.photogrammetry.colmap_rig import camera_sensor
    from ivmp_core.photogrammetry.scale_bars import bar_scale_factor

    t0 = time.perf_counter()
    m = build_model(rig, t.images, rec.poses, rec.tracks, rec.points, obs)  # type: ignore[attr-defined]
    src = m.reconstruction
    out = pycolmap.Reconstruction()
    for cid in (1, 2):
        out.add_camera(src.camera(cid))
        r = pycolmap.Rig(rig_id=cid)
        r.add_ref_sensor(camera_sensor("main" if cid == 1 else "assistant"))
        out.add_rig(r)
    for iid, im in src.images.items():
        f = pycolmap.Frame()
        f.frame_id = iid
        f.rig_id = im.camera_id
        f.rig_from_world = im.cam_from_world()
        img = pycolmap.Image(
            name=im.name,
            keypoints=np.array([p.xy for p in im.points2D]),
            camera_id=im.camera_id,
            image_id=iid,
        )
        img.frame_id = iid
        f.add_data_id(img.data_id)
        out.add_frame(f)
        out.add_image(img)
    new_id = {}
    for pid, p in src.points3D.items():
        tr = pycolmap.Track()
        for el in p.track.elements:
            tr.add_element(el.image_id, el.point2D_idx)
        new_id[pid] = out.add_point3D(p.xyz, tr)
    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_focal_length = opt.refine_extra_params = opt.refine_principal_point = False
    opt.refine_sensor_from_rig = False
    opt.print_summary = False
    opt.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    opt.ceres.loss_function_scale = 3 * NOISE_PX
    so = opt.ceres.solver_options
    so.gradient_tolerance = so.function_tolerance = so.parameter_tolerance = 1e-12
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in out.reg_image_ids():
        cfg.add_image(iid)
    for cid in (1, 2):
        cfg.set_constant_cam_intrinsics(cid)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opt, cfg, out).solve()
    ids = sorted(m.point_of_target)
    xyz = {lab: np.asarray(out.point3D(new_id[m.point_of_target[lab]]).xyz) for lab in ids}
    s, _ = bar_scale_factor(t.bars, xyz)
    bar_ends = {e for b in t.bars for e in (b.target_id_a, b.target_id_b)}
    labels = [lab for lab in ids if lab not in bar_ends]
    pts = pd.DataFrame(
        [(lab, *(s * xyz[lab])) for lab in labels], columns=["target_id", "x_mm", "y_mm", "z_mm"]
    )
    pts[["sx_mm", "sy_mm", "sz_mm"]] = np.nan
    return score(t, rec.tracks, pts, time.perf_counter() - t0, True)  # type: ignore[attr-defined]


def _pool(scores: list[Score]) -> dict[str, object]:
    err = np.concatenate([s.err for s in scores])
    rmse = np.sqrt((err**2).mean(0))
    sig = np.sqrt(np.nanmean(np.concatenate([s.sig for s in scores]) ** 2, axis=0))
    return {
        "rmse": rmse,
        "ratio_paper": rmse / PAPER_RMSE_MM,
        "sig_ratio": sig / rmse,
        "scale_ppm": np.array([s.scale_ppm for s in scores]),
        "flat": np.array([s.flat_err_mm for s in scores]),
        "flat_corr": np.array([s.flat_corr_err_mm for s in scores]),
        "flat_u": np.array([s.flat_u_mm for s in scores]),
        "wrong": sum(s.wrong for s in scores),
        "missing": max(s.missing for s in scores),
        "sec": float(np.mean([s.seconds for s in scores])),
        "bars_ok": sum(s.bars_ok for s in scores),
        "n": len(scores),
    }


def _mean(v: object) -> float:
    """Mean over the runs that have the figure (the bias correction runs on the first few)."""
    a = np.asarray(v, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.mean(a)) if len(a) else float("nan")


def _row(name: str, p: dict[str, object]) -> str:
    r, q, g = p["rmse"], p["ratio_paper"], p["sig_ratio"]
    sc, fl = p["scale_ppm"], p["flat"]
    return (
        f"| {name} | {p['n']} | {r[0]:.4f} / {r[1]:.4f} / {r[2]:.4f} | "  # type: ignore[index]
        f"{q[0]:.3f} / {q[1]:.3f} / {q[2]:.4f} | "  # type: ignore[index]
        f"{np.sqrt(np.mean(sc**2)):.1f} | {np.mean(fl):+.4f} / {np.std(fl):.4f} | "  # type: ignore[operator]
        f"{_mean(p['flat_corr']):+.4f} / {_mean(p['flat_u']):.4f} | "
        + (f"{g[0]:.2f} / {g[1]:.2f} / {g[2]:.2f}" if np.isfinite(g).all() else "-")  # type: ignore[index, arg-type]
        + f" | {p['wrong']} | {p['missing']} | {p['bars_ok']}/{p['n']} | {p['sec']:.2f} |"
    )


HEADER = (
    "| case | runs | RMSE x / y / z mm (rigid) | / paper 0.040, 0.026, 0.366 | scale RMS ppm | "
    "flatness err mean / std mm | bias-corrected err / u mm (<= 5 runs) | sigma / RMSE x / y / z | wrong corr. | "
    "missing | bars pass | s per run |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def monte_carlo(
    t: Truth,
    runs: int,
    rig: Rig,
    params: AdjustParams,
    seed0: int = 0,
    rig_cov: np.ndarray | None = None,
) -> tuple[list[Score], list[Score]]:
    out, ind = [], []
    for k in range(runs):
        obs = noisy(t, seed0 + k)
        s, (rec, _) = chain(t, obs, rig, params, k < 5, rig_cov)
        out.append(s)
        if params == AdjustParams() and k < 5:
            ind.append(independent_ba(t, obs, rig, rec))
        print(f"  run {k + 1}/{runs}: {s.seconds:.1f} s", file=sys.stderr)
    return out, ind


def rendered_errors(
    store: Any, run: dict, p3: pd.DataFrame
) -> tuple[np.ndarray, np.ndarray, pd.DataFrame]:
    """(errors (N, 3) mm, true target ids, truth table) of a stored run's points3d ``p3``.

    The coded targets fix a rigid alignment of the truth onto the estimate; every point then
    takes its nearest true target (uncoded labels are the run's own), and the errors are left
    after a rigid least-squares fit of those targets, in the estimate's (antenna) frame."""
    acquire = Path(store.ref_from_run(run, "acquire").dir)
    truth = pd.read_parquet(acquire / "truth_targets.parquet").set_index("target_id")
    truth = truth[["x_mm", "y_mm", "z_mm"]]
    coded = p3[p3["target_id"].isin(truth.index)]
    est_c = coded[["x_mm", "y_mm", "z_mm"]].to_numpy()
    tru_c = truth.loc[coded["target_id"]].to_numpy()
    cp, cq = tru_c.mean(0), est_c.mean(0)
    u, _, vt = np.linalg.svd((tru_c - cp).T @ (est_c - cq))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = (u @ d @ vt).T
    tru_all = (truth.to_numpy() - cp) @ rot.T + cq
    est = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
    nearest = np.argmin(((est[:, None, :] - tru_all[None]) ** 2).sum(-1), axis=1)
    ids = truth.index.to_numpy()[nearest]
    aligned, _ = _align(truth.loc[ids].to_numpy(), est, scale=False)
    return est - aligned, ids, truth


def rendered(run_id: str, store_root: str | None) -> None:
    """Score a stored demo run: adjust's points3d vs acquire's truth_targets (nearest match)."""
    from tasks.storage.store import Store

    store = Store(store_root)
    run = store.read_run(run_id)
    p3 = pd.read_parquet(Path(store.ref_from_run(run, "adjust").dir) / "points3d.parquet")
    err, ids, truth = rendered_errors(store, run, p3)
    dup = len(ids) - len(set(ids))
    true = truth.loc[ids].to_numpy()
    est = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
    rmse = np.sqrt((err**2).mean(0))
    sig = np.sqrt((p3[["sx_mm", "sy_mm", "sz_mm"]].to_numpy() ** 2).mean(0))
    _, k = _align(est, true, scale=True)
    flat = (
        evaluate_flatness(est, FLAT).flatness_mm
        - evaluate_flatness(truth.to_numpy(), FLAT).flatness_mm
    )
    print(
        f"\n## Rendered run {run_id} (full chain from images; uncoded matched by nearest position)\n"
    )
    print(
        "| targets | RMSE x / y / z mm | / paper | sigma / RMSE | scale ppm | flatness err mm | duplicate matches |"
    )
    print("|---|---|---|---|---|---|---|")
    q = rmse / PAPER_RMSE_MM
    g = sig / rmse
    print(
        f"| {len(p3)} of {len(truth)} | {rmse[0]:.4f} / {rmse[1]:.4f} / {rmse[2]:.4f} | "
        f"{q[0]:.3f} / {q[1]:.3f} / {q[2]:.4f} | {g[0]:.2f} / {g[1]:.2f} / {g[2]:.2f} | "
        f"{(1 / k - 1) * 1e6:+.1f} | {flat:+.4f} | {dup} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=30, help="Monte Carlo runs, default scene")
    ap.add_argument("--quick", action="store_true", help="fewer runs everywhere")
    ap.add_argument("--rendered", metavar="RUN_ID", help="score a stored full-resolution run")
    ap.add_argument("--store", default=None, help="store root for --rendered")
    ap.add_argument(
        "--section",
        choices=("all", "default", "seeds", "second"),
        default="all",
        help="run one table only",
    )
    a = ap.parse_args()
    if a.rendered:
        rendered(a.rendered, a.store)
        return
    runs = 6 if a.quick else a.runs
    few = 3 if a.quick else 5
    print(f"# Photogrammetry accuracy, observation level (noise {NOISE_PX} px per axis)\n")
    print(
        "Initial values from `reconstruct` (RECON), adjusted by `adjust`; rigid alignment of the "
        "truth onto the result; axes of the antenna datum (x along, y across, z normal).\n"
    )
    if a.section in ("all", "default"):
        default_scene(runs, few)
    if a.section in ("all", "seeds"):
        five_seeds(3 if a.quick else 5)
    if a.section in ("all", "second"):
        second_scene(few * 2)


DISTORTION = AdjustParams(refine_distortion=True)


def default_scene(runs: int, few: int) -> None:
    t = simulate(SceneParams(), 0, pose_errors=False)
    print("## Default scene (10 m x 2.5 m, 191 targets + 4 bar ends, 24 stations)\n")
    print(HEADER)
    base, ind = monte_carlo(t, runs, t.rig, AdjustParams())
    print(_row("rig, calibrated exactly (truth rig)", _pool(base)))
    print(_row("independent poses, calibrated, bar scale", _pool(ind)))
    cal, cal_cov = calibration(t.rig, 0)
    variants = (
        ("rig, plate calibration (obs. level)", AdjustParams()),
        (
            "rig, plate cal. + self-cal. f, c, k1..k3, p1 p2",
            AdjustParams(
                refine_focal_length=True, refine_principal_point=True, refine_distortion=True
            ),
        ),
        ("rig, plate cal. + self-cal. k1..k3, p1 p2", DISTORTION),
        (
            "rig, plate cal., relative pose refined, bar scale",
            AdjustParams(refine_sensor_from_rig=True),
        ),
    )
    for name, prm in variants:
        print(_row(name, _pool(monte_carlo(t, few, cal, prm, 100, cal_cov)[0])))
    print(f"\nPlate calibration used above: {calibration_errors(t.rig, cal)}")
    zone_bias = [
        evaluate_flatness(
            np.stack([t.xyz[i] for i in t.panel_ids])
            + np.random.default_rng(k).normal(0, 0.005, (len(t.panel_ids), 3)),
            FLAT,
        ).flatness_mm
        - t.flatness_mm
        for k in range(20)
    ]
    print(
        "\nminimum-zone bias of the true points + 0.005 mm iid noise per axis: "
        f"{np.mean(zone_bias):+.4f} mm"
    )


def five_seeds(n: int) -> None:
    print("\n## Five seeds (image noise, platform positioning, plate calibration)\n")
    print(HEADER)
    seeds: dict[str, list[Score]] = {"calibrated": [], "self-calibrated k1..k3, p1 p2": []}
    for seed in range(n):
        ts = simulate(SceneParams(), seed + 1, pose_errors=True)
        (rig_s, cov_s), obs_s = calibration(ts.rig, seed + 1), noisy(ts, 200 + seed)
        print(f"  seed {seed + 1}: {calibration_errors(ts.rig, rig_s)}", file=sys.stderr)
        for name, prm in zip(seeds, (AdjustParams(), DISTORTION), strict=True):
            seeds[name].append(chain(ts, obs_s, rig_s, prm, rig_cov=cov_s)[0])
    for name, got in seeds.items():
        print(_row(f"seeds, plate calibration, {name}", _pool(got)))
    for name, got in seeds.items():
        flat = [s.flat_err_mm for s in got]
        corr = [s.flat_corr_err_mm for s in got]
        print(
            f"\nflatness std over seeds ({name}): {np.std(flat):.4f} mm raw, "
            f"{np.std(corr):.4f} mm bias-corrected (issue: <= 0.003 mm)"
        )


def second_scene(runs: int) -> None:
    print("\n## Second scene (6 m x 2 m, 130 targets, waves 0.5 mm)\n")
    print(HEADER)
    t2 = simulate(SECOND, 3, pose_errors=True)
    got = monte_carlo(t2, runs, t2.rig, AdjustParams(), 300)[0]
    print(_row("second scene, rig calibrated exactly", _pool(got)))
    cal, cal_cov = calibration(t2.rig, 3)
    got = monte_carlo(t2, 3, cal, DISTORTION, 400, cal_cov)[0]
    print(_row("second scene, plate cal. + self-cal. k1..k3, p1 p2", _pool(got)))


if __name__ == "__main__":
    main()
