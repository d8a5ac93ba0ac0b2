"""The eccentricity correction's target radius on a stored rendered run (adjust v11).

A circular target's measured image point is its dot's centroid; the adjustment subtracts the
predicted eccentricity (centroid minus image of the 3D centre, `network_eccentricity`), which
grows with the square of the target's radius, and measures that radius from the images: the
median over a target's images of its measured semi-major axis over the one a 1 mm target has
there. This bench, on one stored rendered demo run (truth read only here, for scoring), shows:

1. extraction's centres against the renderer's true centroids (`uc_px`): the centring error by
   image radius (mean radial part) and dot size, against the stated sigma;
2. the measured semi-major axis against the true one of the dot's distorted image, by size and
   by image radius: raw, and blur-corrected from extraction's own edge width
   (`blur_corrected_axes_px`);
3. the self-calibrating (and the fixed-rig) adjustment of *noise-free* observations, the true
   centroids, with the semi-axes as extraction measured them: with the blur correction (the
   product), without it (edge widths dropped), and with the exact axes. Without noise any
   error left is the correction's: the z RMSE and the bend along the panel (the x^2 term of
   a quadratic fitted to the z errors, um at the panel's ends), and sigma0.

Before adjust v11 the unit axis was the pinhole ellipse's and the measured axis was not
blur-corrected: the radius came out 2-6 % short, and the noise-free self-calibrated network of
the quick demo bent by -25 um (the first row of table 3; docs/eccentricity_radius.md).

Usage: .venv/bin/python bench/eccentricity_radius.py --store DIR --run RUN_ID
(a rendered demo run, e.g. of `bench/self_calibration.py --store DIR`; quick or full)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ivmp_core.geometry.camera_model import Rig  # noqa: E402
from ivmp_core.photogrammetry.adjust_params import AdjustParams  # noqa: E402
from ivmp_core.photogrammetry.bundle_adjustment import adjust  # noqa: E402
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams  # noqa: E402
from ivmp_core.photogrammetry.reconstruction import reconstruct  # noqa: E402
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec  # noqa: E402
from ivmp_core.targets.centre_bias import blur_corrected_axes_px  # noqa: E402
from tasks.storage.store import Store  # noqa: E402

SELF = dict(
    refine_sensor_from_rig=True,
    refine_focal_length=True,
    refine_principal_point=True,
    refine_distortion=True,
)
RADII_PX = ((0, 200), (200, 400), (400, 600), (600, 800), (800, 5000))
SIZES_PX = ((0, 3), (3, 4), (4, 5), (5, 7), (7, 10), (10, 1000))


def matched_truth(obs: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Per observation, the renderer's truth of the dot it measured (nearest true centroid
    within 1 px; unmatched rows NaN): target_id, uc_px, vc_px, and the exact semi-axes of the
    dot's distorted image (`major_d_px`, `minor_d_px`)."""
    cols = ["target_id", "uc_px", "vc_px", "major_px", "minor_px"]
    out = pd.DataFrame(np.nan, index=obs.index, columns=cols)
    for img, g in obs.groupby("image_id"):
        t = truth[truth["image_id"] == img]
        if not len(t):
            continue
        d, k = cKDTree(t[["uc_px", "vc_px"]].to_numpy()).query(g[["u_px", "v_px"]].to_numpy())
        ok = d < 1.0
        out.loc[g.index[ok], cols] = t.iloc[k[ok]][cols].to_numpy(dtype=float)
    return out


def distorted_truth_axes(
    run: dict, store: Store, obs: pd.DataFrame, m: pd.DataFrame, images: pd.DataFrame
) -> np.ndarray:
    """(n, 2) exact semi-axes of each matched dot's distorted image (from the true scene,
    poses and rig, as the observation-level simulator states them)."""
    from scipy.spatial.transform import Rotation

    from ivmp_core.simulation.observations import measured_axes_px
    from ivmp_core.simulation.scene import SceneParams, build_scene

    acq = Path(store.ref_from_run(run, "acquire").dir)
    scene = build_scene(SceneParams.model_validate(run["config"]["scene"]))
    rig = Rig.model_validate(run["config"]["rig"])
    poses = pd.read_parquet(acq / "truth_poses.parquet").set_index("image_id")
    camera_of = images.set_index("image_id")["camera"]
    axes = np.full((len(obs), 2), np.nan)
    matched = m["target_id"].notna().to_numpy()
    for img in obs["image_id"].unique():
        rows = np.flatnonzero(matched & (obs["image_id"] == img).to_numpy())
        if not len(rows):
            continue
        p = poses.loc[img]
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = Rotation.from_quat([p.qx, p.qy, p.qz, p.qw]).as_matrix()
        cam_from_world[:3, 3] = [p.tx_mm, p.ty_mm, p.tz_mm]
        ids = m["target_id"].to_numpy()[rows].astype(int)
        axes[rows] = measured_axes_px(scene, rig.intrinsics(camera_of[img]), cam_from_world, ids)
    return axes


def bend_um(est: np.ndarray, err_z: np.ndarray) -> float:
    """The x^2 coefficient (um at the panel's ends) of a quadratic fitted to the z errors."""
    x, y = est[:, 0], est[:, 1]
    xs = (x - x.mean()) / max(np.ptp(x) / 2, 1e-9)
    ys = (y - y.mean()) / max(np.ptp(y) / 2, 1e-9)
    q = np.c_[np.ones_like(xs), xs, ys, xs**2, xs * ys, ys**2]
    return float(np.linalg.lstsq(q, err_z, rcond=None)[0][3] * 1000)


def noise_free_adjustment(
    o: pd.DataFrame, images: pd.DataFrame, rig: Rig, bars: list, true_of: np.ndarray, xyz: dict,
    params: AdjustParams,
) -> tuple[np.ndarray, float, float]:  # fmt: skip
    """An adjustment of ``o`` scored against the truth: per-axis RMSE (mm, antenna frame after
    a rigid fit), the bend along the panel (um) and sigma0."""
    rec = reconstruct(o, images, rig, ReconstructParams())
    r = adjust(o, images, rig, rec.poses, rec.tracks, rec.points, bars, params, None)
    tr = rec.tracks
    truth_of = pd.Series(true_of[tr["obs_index"].to_numpy()], index=tr.index)
    major = truth_of.groupby(tr["target_id"].astype(str)).agg(lambda s: s.mode().iloc[0])
    ids = major.loc[r.points3d["target_id"].astype(str)].to_numpy()
    keep = np.array([int(i) in xyz for i in ids])
    est = r.points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()[keep]
    true = np.stack([xyz[int(i)] for i in ids[keep]])
    cp, cq = true.mean(0), est.mean(0)
    u, _, vt = np.linalg.svd((true - cp).T @ (est - cq))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    err = est - ((true - cp) @ (u @ d @ vt) + cq)
    return np.sqrt((err**2).mean(0)), bend_um(est, err[:, 2]), float(r.summary["sigma0"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--run", required=True)
    args = ap.parse_args()
    root = Path(args.store)
    store = Store(root / "store" if (root / "store").is_dir() else root)
    run = store.read_run(args.run)
    acq = Path(store.ref_from_run(run, "acquire").dir)
    obs = pd.read_parquet(Path(store.ref_from_run(run, "extract").dir) / "observations.parquet")
    images = pd.read_parquet(acq / "images.parquet")
    truth = pd.read_parquet(acq / "truth_image_points.parquet")
    m = matched_truth(obs, truth)
    ok = m["target_id"].notna().to_numpy()
    print(f"run {args.run}: {ok.sum()} of {len(obs)} observations matched to the truth\n")

    # 1. centring against the true centroids
    e = obs[["u_px", "v_px"]].to_numpy() - m[["uc_px", "vc_px"]].to_numpy()
    wh = images.set_index("image_id").loc[obs["image_id"], ["width_px", "height_px"]].to_numpy()
    rv = obs[["u_px", "v_px"]].to_numpy() - (wh - 1) / 2
    r_img = np.hypot(*rv.T)
    radial = (e * rv).sum(1) / np.maximum(r_img, 1.0)
    print(
        "| image radius px | n | mean radial centring error px | RMS error px | stated sigma px |"
    )
    print("|---|---|---|---|---|")
    for lo, hi in RADII_PX:
        s = ok & (r_img >= lo) & (r_img < hi)
        if s.any():
            print(
                f"| {lo}-{hi} | {s.sum()} | {radial[s].mean():+.4f} | "
                f"{np.sqrt((e[s] ** 2).mean()):.4f} | {np.sqrt((obs['sigma_px'][s] ** 2).mean()):.4f} |"
            )

    # 2. measured axes against the exact distorted ones
    exact = distorted_truth_axes(run, store, obs, m, images)
    a, b = obs["semi_major_px"].to_numpy(), obs["semi_minor_px"].to_numpy()
    fixed = blur_corrected_axes_px(a, b, obs["edge_width_px"].to_numpy())
    raw_r, fix_r = a / exact[:, 0], fixed[:, 0] / exact[:, 0]
    print("\n| true semi-minor px | n | measured / true semi-major: raw | blur-corrected |")
    print("|---|---|---|---|")
    for lo, hi in SIZES_PX:
        s = ok & (exact[:, 1] >= lo) & (exact[:, 1] < hi)
        if s.any():
            print(
                f"| {lo}-{hi} | {s.sum()} | {np.median(raw_r[s]):.4f} | {np.median(fix_r[s]):.4f} |"
            )
    print("\n| image radius px | raw | blur-corrected |")
    print("|---|---|---|")
    for lo, hi in RADII_PX:
        s = ok & (r_img >= lo) & (r_img < hi)
        if s.any():
            print(f"| {lo}-{hi} | {np.median(raw_r[s]):.4f} | {np.median(fix_r[s]):.4f} |")

    # 3. noise-free adjustments
    rig = Rig.model_validate(run["config"]["rig"])
    bars = [
        ScaleBarSpec(
            bar_id=int(x.bar_id),
            target_id_a=str(x.target_id_a),
            target_id_b=str(x.target_id_b),
            certified_length_mm=float(x.certified_length_mm),
        )
        for x in pd.read_parquet(acq / "truth_scale_bars.parquet").itertuples()
    ]
    tt = pd.read_parquet(acq / "truth_targets.parquet")
    xyz = {int(t.target_id): np.array([t.x_mm, t.y_mm, t.z_mm]) for t in tt.itertuples()}
    o0 = obs[ok].reset_index(drop=True)
    true_of = m["target_id"].to_numpy()[ok].astype(int)
    o0[["u_px", "v_px"]] = m[["uc_px", "vc_px"]].to_numpy()[ok]
    # Before v11: the measured axis over the pinhole ellipse's unit axis, not blur-corrected;
    # fed to today's rule (distorted unit axis) as the measured axis scaled by distorted /
    # pinhole, the same ratio.
    pinhole = m["major_px"].to_numpy()[ok]
    variants = {
        "before v11: as measured, over the pinhole unit axis": o0.assign(
            semi_major_px=o0["semi_major_px"] * exact[ok, 0] / pinhole, edge_width_px=0.0
        ),
        "axes as measured, blur-corrected (the product)": o0,
        "axes as measured, no blur correction": o0.assign(edge_width_px=0.0),
        "exact axes of the distorted dot": o0.assign(
            semi_major_px=exact[ok, 0], semi_minor_px=exact[ok, 1], edge_width_px=0.0
        ),
    }
    print("\nnoise-free observations (the true centroids), the rig started at the truth\n")
    print("| semi-axes | calibration | RMSE x / y / z um | bend along the panel um | sigma0 |")
    print("|---|---|---|---|---|")
    for name, o in variants.items():
        for cal, extra in (("self-calibrating", SELF), ("rig held", {})):
            params = AdjustParams(propagate_calibration=False, **extra)  # type: ignore[arg-type]
            rmse, bend, s0 = noise_free_adjustment(o, images, rig, bars, true_of, xyz, params)
            print(
                f"| {name} | {cal} | {' / '.join(f'{v * 1000:.1f}' for v in rmse)} | "
                f"{bend:+.1f} | {s0:.4f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
