"""Network checks of a stored real run for `bench/real_panel.py` (not a script of its own).

- `weakened_registration`: the run's own observations with the coded observations of some
  stations deleted except two codes; `reconstruct` again, in-process, on the same rig; the
  weakened stations' poses and every observation's target against the untouched reconstruct.
- `rig_vs_independent`: the adjusted run's observations adjusted again by pycolmap, once with
  the rig constraint (one pose per station, the adjusted relative pose held) and once with an
  independent pose per image (7-DoF gauge, so no scale from the baseline), intrinsics held at
  the run's self-calibrated values in both; 3D points compared after a similarity, sigma0, RMS.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.geometry.kinematics import invert
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.reconstruction import reconstruct
from tasks.self_calibration import read_initial_rig
from tasks.storage.stage_outputs import read_rig


def _station_images(images: pd.DataFrame, station: int) -> list[str]:
    return images.loc[images["station_id"] == station, "image_id"].tolist()


def _weakened(
    obs: pd.DataFrame, images: pd.DataFrame, stations: list[int], keep: int
) -> pd.DataFrame:
    """Coded observations of ``stations`` deleted but those of ``keep`` codes seen in both
    cameras (the lowest numbers); everything else, uncoded rows included, untouched."""
    drop = np.zeros(len(obs), dtype=bool)
    for s in stations:
        mine = obs["image_id"].isin(_station_images(images, s)).to_numpy()
        coded = mine & obs["code_id"].notna().to_numpy()
        per_image = obs[coded].groupby("code_id")["image_id"].nunique()
        kept = sorted(per_image[per_image == 2].index.tolist())[:keep]
        drop |= coded & ~obs["code_id"].isin(kept).to_numpy()
    return obs[~drop]


def _pose_delta(a: pd.Series, b: pd.Series) -> tuple[float, float]:
    """Camera-centre distance and rotation angle (deg) between two recon_poses rows."""
    import pycolmap

    def mat(p: pd.Series) -> np.ndarray:
        r = pycolmap.Rotation3d(np.array([p.qx, p.qy, p.qz, p.qw])).matrix()
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, [p.tx_mm, p.ty_mm, p.tz_mm]
        return m

    ma, mb = mat(a), mat(b)
    dc = float(np.linalg.norm(invert(ma)[:3, 3] - invert(mb)[:3, 3]))
    cos = (np.trace(ma[:3, :3] @ mb[:3, :3].T) - 1) / 2
    return dc, float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def _wrong_targets(full: Any, weak: Any, obs_index: np.ndarray) -> tuple[int, int]:
    """(observations in both reconstructions, those on another target): each weakened target
    stands for the full-run target most of its observations belong to (uncoded labels are
    per run); an observation whose full-run target differs from that is on another target."""
    tf = full.tracks.set_index("obs_index")["target_id"]
    tw = weak.tracks.assign(obs_index=obs_index[weak.tracks["obs_index"].to_numpy()])
    tw = tw.set_index("obs_index")["target_id"]
    both = tf.index.intersection(tw.index)
    pairs = pd.DataFrame({"weak": tw[both].to_numpy(), "full": tf[both].to_numpy()})
    major = pairs.groupby("weak")["full"].agg(lambda x: x.value_counts().index[0])
    return len(both), int((pairs["full"] != pairs["weak"].map(major)).sum())


def weakened_registration(
    dirs: dict[str, Path], stations: list[int] | None, keeps: tuple[int, ...] = (2, 1, 0)
) -> dict[str, Any]:
    """See the module doc; ``stations`` None: the two registered stations with most codes
    (the first station aside); one reconstruction per number of codes kept."""
    obs = pd.read_parquet(dirs["extract"] / "observations.parquet")
    images = pd.read_parquet(dirs["acquire"] / "images.parquet")
    rig = read_initial_rig(dirs["reconstruct"]) or read_rig(dirs["calibrate"])
    params = ReconstructParams()
    t0 = time.perf_counter()
    full = reconstruct(obs, images, rig, params)
    seconds = [time.perf_counter() - t0]
    if stations is None:
        coded = obs[obs["code_id"].notna()].merge(images[["image_id", "station_id"]])
        n = coded.groupby("station_id")["code_id"].nunique()
        first = full.summary["first_station"]
        stations = [int(s) for s in n.drop(first, errors="ignore").sort_values().index[-2:]]
    pf = full.poses.set_index("station_id")
    mine_images = sum((_station_images(images, s) for s in stations), [])
    rows, runs = [], []
    for keep in keeps:
        weak_obs = _weakened(obs, images, stations, keep)
        t0 = time.perf_counter()
        weak = reconstruct(weak_obs.reset_index(drop=True), images, rig, params)
        seconds.append(time.perf_counter() - t0)
        n_both, wrong = _wrong_targets(full, weak, weak_obs.index.to_numpy())
        pw = weak.poses.set_index("station_id")
        mine = weak.tracks[weak.tracks["image_id"].isin(mine_images)]
        runs.append(
            {
                "keep": keep,
                "n_registered": int(weak.poses["registered"].sum()),
                "observations_compared": n_both,
                "on_another_target": wrong,
                "weak_station_tracks": int(len(mine)),
                "weak_station_rms_px": float(np.sqrt(np.mean(mine["residual_px"] ** 2))),
            }
        )
        for s in stations:
            ok = bool(pw.at[s, "registered"])
            dc, dr = _pose_delta(pf.loc[s], pw.loc[s]) if ok else (np.nan, np.nan)
            codes = weak_obs[weak_obs["image_id"].isin(_station_images(images, s))]["code_id"]
            rows.append(
                {
                    "station": s,
                    "codes_left": int(codes.nunique()),
                    "registered": ok,
                    "method": pw.at[s, "method"] if ok else str(pw.at[s, "reason"])[-90:],
                    "n_inliers": int(pw.at[s, "n_inliers"]),
                    "centre_vs_full_mm": dc,
                    "rotation_vs_full_deg": dr,
                }
            )
    full_mine = full.tracks[full.tracks["image_id"].isin(mine_images)]
    return {
        "station_ids": stations,
        "stations": rows,
        "runs": runs,
        "n_registered_full": int(full.poses["registered"].sum()),
        "full_station_tracks": int(len(full_mine)),
        "full_station_rms_px": float(np.sqrt(np.mean(full_mine["residual_px"] ** 2))),
        "seconds": seconds,
    }


def print_weakened(out: dict[str, Any]) -> None:
    print(
        f"\n4. registration for real code density: coded observations of stations "
        f"{out['station_ids']} deleted except 2, 1 or 0 codes (seen in both cameras), "
        "reconstructed again; pose against the untouched reconstruction (both initial, "
        "before the adjustment)"
    )
    print("| station | codes left | registered | method / reason | inliers | centre vs full | "
          "rotation vs full |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in out["stations"]:
        print(
            f"| {r['station']} | {r['codes_left']} | {r['registered']} | {r['method']} | "
            f"{r['n_inliers']} | {r['centre_vs_full_mm']:.2f} | {r['rotation_vs_full_deg']:.3f} deg |"
        )
    print("| codes kept | stations registered | observations in both | on another target | "
          "track rows in the two stations | their RMS px |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    print(
        f"| all (untouched) | {out['n_registered_full']} | - | - | {out['full_station_tracks']} |"
        f" {out['full_station_rms_px']:.3f} |"
    )
    for r in out["runs"]:
        print(
            f"| {r['keep']} | {r['n_registered']} | {r['observations_compared']} | "
            f"{r['on_another_target']} | {r['weak_station_tracks']} | "
            f"{r['weak_station_rms_px']:.3f} |"
        )
    print("reconstruct seconds: " + ", ".join(f"{v:.1f}" for v in out["seconds"]))


def stage_dirs(store: Path, run_id: str) -> dict[str, Path]:
    record = json.loads((store / "runs" / run_id / "run.json").read_text())
    return {k: Path(v["dir"]) for k, v in record["stages"].items()}


def stored_run_args(doc: str, steps: int) -> tuple[Any, dict[str, Path], Any, Any]:
    """The `--run RUN [--steps N]` command line of the real-run benches: (args, the run's stage
    directories in $IVMP_STORE (default ./artifacts), its final adjustment's model and rig)."""
    import argparse
    import os

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", type=int, default=steps)
    args = ap.parse_args()
    store = Path(os.environ.get("IVMP_STORE", Path(__file__).resolve().parents[1] / "artifacts"))
    dirs = stage_dirs(store, args.run)
    model, rig, _ = _adjusted_model(dirs)
    return args, dirs, model, rig


def _adjusted_model(dirs: dict[str, Path]) -> tuple[Any, Any, pd.DataFrame]:
    """(ColmapModel of the final adjustment's used observations, eccentricity-corrected, its
    rig, the used residual rows) from a stored run."""
    from ivmp_core.geometry.camera_model import Rig
    from ivmp_core.photogrammetry.colmap_model import build_model

    adj = dirs["adjust"]
    rig = Rig.model_validate(json.loads((adj / "adjust_summary.json").read_text())["rig_used"])
    res = pd.read_parquet(adj / "residuals.parquet")
    res = res[res["used"]].reset_index(drop=True)
    obs = pd.read_parquet(dirs["extract"] / "observations.parquet")
    obs = obs.assign(obs_index=np.arange(len(obs)))
    ecc = res.set_index("obs_index")[["eccentricity_du_px", "eccentricity_dv_px"]]
    corr = ecc.reindex(obs["obs_index"]).fillna(0.0).to_numpy()
    obs["u_px"] = obs["u_px"].to_numpy() - corr[:, 0]
    obs["v_px"] = obs["v_px"].to_numpy() - corr[:, 1]
    images = pd.read_parquet(dirs["acquire"] / "images.parquet")
    poses = pd.read_parquet(adj / "adjusted_poses.parquet")
    points = pd.read_parquet(adj / "points3d.parquet")
    model = build_model(rig, images, poses, res[["obs_index", "target_id"]], points, obs)
    return model, rig, res


def _per_image(rec: Any) -> list[Any]:
    """A copy of ``rec`` with every image its own rig and frame (no rig constraint)."""
    import pycolmap

    out = pycolmap.Reconstruction()
    for cam in rec.cameras.values():
        out.add_camera(cam)
    for iid, im in rec.images.items():
        r = pycolmap.Rig(rig_id=iid)
        r.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, im.camera_id))
        out.add_rig(r)
        f = pycolmap.Frame()
        f.frame_id, f.rig_id, f.rig_from_world = iid, iid, im.cam_from_world()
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
    ids = {}
    for pid, p in rec.points3D.items():
        tr = pycolmap.Track()
        for el in p.track.elements:
            tr.add_element(el.image_id, el.point2D_idx)
        ids[pid] = out.add_point3D(p.xyz, tr)
    return [out, ids]


def _solve(rec: Any, rig_constrained: bool) -> float:
    import pycolmap

    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_focal_length = opt.refine_extra_params = opt.refine_principal_point = False
    opt.refine_sensor_from_rig = False
    opt.print_summary = False
    opt.ceres.loss_function_type = pycolmap.LossFunctionType.TRIVIAL
    so = opt.ceres.solver_options
    so.gradient_tolerance = so.function_tolerance = so.parameter_tolerance = 1e-12
    so.max_num_iterations = 200
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        cfg.add_image(iid)
    for cid in rec.cameras:
        cfg.set_constant_cam_intrinsics(cid)
    if rig_constrained:  # the baseline holds the scale: fixing one station is the datum
        cfg.set_constant_rig_from_world_pose(min(rec.frames))
    else:
        cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    t0 = time.perf_counter()
    pycolmap.create_default_bundle_adjuster(opt, cfg, rec).solve()
    return time.perf_counter() - t0


def _residuals_px(rec: Any) -> np.ndarray:
    """(M, 2) observed minus projected, px, every track element."""
    out = []
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        pts = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        if not pts:
            continue
        xy = np.array([a for a, _ in pts])
        xyz = np.array([b for _, b in pts])
        proj = cam.img_from_cam(im.cam_from_world() * xyz, check_cheirality=False)
        out.append(xy - proj)
    return np.vstack(out)


def rig_vs_independent(dirs: dict[str, Path]) -> dict[str, Any]:
    """See the module doc."""
    from ivmp_core.flatness.comparison import fit_similarity
    from ivmp_core.flatness.evaluation import evaluate_flatness

    model, _, res = _adjusted_model(dirs)
    sigma = float(np.median(res["sigma_px"]))
    rec = model.reconstruction
    indep, new_id = _per_image(rec)
    n_obs = sum(len(p.track.elements) for p in rec.points3D.values())
    n_pts, n_img, n_frames = len(rec.points3D), len(rec.images), len(rec.frames)
    rows = {}
    for label, r, constrained, unknowns in (
        ("rig-constrained", rec, True, 3 * n_pts + 6 * (n_frames - 1)),
        ("independent poses", indep, False, 3 * n_pts + 6 * n_img - 7),
    ):
        seconds = _solve(r, constrained)
        e = _residuals_px(r)
        rms = float(np.sqrt(np.mean(e**2)))
        dof = 2 * len(e) - unknowns
        rows[label] = {
            "rms_px": rms,
            "rms_uv_px": np.sqrt(np.mean(e**2, axis=0)),
            "sigma0": float(np.sqrt(np.sum(e**2) / dof)) / sigma,
            "redundancy": dof,
            "seconds": seconds,
        }
    labels = sorted(model.point_of_target)
    a = np.array([rec.point3D(model.point_of_target[t]).xyz for t in labels])
    b = np.array([indep.point3D(new_id[model.point_of_target[t]]).xyz for t in labels])
    points = pd.read_parquet(dirs["adjust"] / "points3d.parquet").set_index("target_id")
    surface = points["on_surface"].reindex(labels).fillna(False).to_numpy(bool)
    fit = fit_similarity(b, a)
    ivmp = points.loc[labels, ["x_mm", "y_mm", "z_mm"]].to_numpy()
    to_ivmp = fit_similarity(a, ivmp)
    flat = {
        "rig-constrained": evaluate_flatness(a[surface]).flatness_mm,
        "independent poses": evaluate_flatness(fit.apply(b)[surface]).flatness_mm,
        "ivmp adjust (self-calibrating)": evaluate_flatness(ivmp[surface]).flatness_mm,
    }
    return {
        "rows": rows,
        "n_points": n_pts,
        "n_observations": n_obs,
        "n_images": n_img,
        "n_stations": n_frames,
        "sigma_px": sigma,
        "independent_vs_rig_rms": fit.rmse_mm,
        "independent_scale": fit.scale,
        "rig_vs_ivmp_rms": to_ivmp.rmse_mm,
        "flatness": flat,
    }


def print_rig_vs_independent(out: dict[str, Any]) -> None:
    print(
        f"\n5. rig-constrained vs independent poses: the run's {out['n_observations']} used "
        f"observations ({out['n_images']} images, {out['n_stations']} stations, "
        f"{out['n_points']} targets), eccentricity-corrected, adjusted again by pycolmap with "
        "the run's self-calibrated intrinsics held; squared loss"
    )
    print("| poses | RMS px | RMS u / v px | sigma0 (vs median sigma_px "
          f"{out['sigma_px']:.4f}) | redundancy | s |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for label, r in out["rows"].items():
        print(
            f"| {label} | {r['rms_px']:.4f} | {r['rms_uv_px'][0]:.4f} / {r['rms_uv_px'][1]:.4f} | "
            f"{r['sigma0']:.2f} | {r['redundancy']} | {r['seconds']:.1f} |"
        )
    d, e = out["independent_vs_rig_rms"], out["rig_vs_ivmp_rms"]
    print(
        f"3D points, independent onto rig-constrained after a similarity (scale "
        f"{out['independent_scale']:.6f}): RMS {d[0]:.4f} / {d[1]:.4f} / {d[2]:.4f} (nominal "
        f"units); rig-constrained onto IVMP's adjusted points: {e[0]:.4f} / {e[1]:.4f} / {e[2]:.4f}"
    )
    print(
        "flatness (minimum zone, on-surface targets): "
        + "; ".join(f"{k} {v:.4f}" for k, v in out["flatness"].items())
    )
