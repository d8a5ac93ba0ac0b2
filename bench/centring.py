"""Centring error against extraction's sigma, per dot size, at the quick and full resolutions.

    .venv/bin/python bench/centring.py [--stations 4] [--profiles quick,full] [--seed 0]

Renders the demo's scene from a few planned stations with both cameras (`render_rig`, the
demo's RenderParams) at each camera profile; at 'quick' the targets are scaled by the binning
as `ivmp demo --quick` does (the same dot size in pixels, 4x larger on the panel, sharper in
pixels: the lens blur and diffraction are physical). Extraction (`detect_targets`, default
parameters) is matched to the renderer's truth and scored per minor-axis diameter bin:

* err_c: measured centre - the area centroid of the dot's distorted image (what an ellipse fit
  to the edges follows; the adjustment's centre-bias model aims at it);
* err_p: measured centre corrected for the centre bias (perspective eccentricity and the lens
  distortion over the dot, `centre_bias_px`, true normal and radius) - the projected 3-D centre
  (what the adjustment models);
* sigma: extraction's sigma_px (RMS over the bin);
* z = RMS(err / sigma) per axis from the full 2x2 covariance (1: honest; > 1: understated).

Baseline: the same quantities at full resolution (the profile the sigma model was tuned on).
The truth is read only here (a bench).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ivmp_core.geometry.camera_model import PROFILES, default_rig  # noqa: E402
from ivmp_core.geometry.kinematics import PlatformMount  # noqa: E402
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose  # noqa: E402
from ivmp_core.simulation.imaging import RenderParams  # noqa: E402
from ivmp_core.simulation.render import render_rig  # noqa: E402
from ivmp_core.simulation.scene import SceneParams, build_scene  # noqa: E402
from ivmp_core.targets.centre_bias import centre_bias_px  # noqa: E402
from ivmp_core.targets.detection import ExtractionParams, detect_targets  # noqa: E402

BINS = (4.0, 5.0, 6.0, 8.0, 12.0, 20.0, 1e4)


def measured(profile: str, n_stations: int, seed: int) -> pd.DataFrame:
    """One row per matched target and image: errors, sigma, covariance, size."""
    binning = PROFILES[profile].binning
    base = SceneParams()
    targets = base.targets.model_copy(update={"diameter_mm": base.targets.diameter_mm * binning})
    scene = build_scene(base.model_copy(update={"targets": targets, "seed": seed}))
    rig = default_rig(profile)
    plan = plan_stations(scene, rig, PlanParams())
    params = ExtractionParams(code_bits=scene.n_bits)
    order = np.argsort(scene.target_id)
    rows = []
    for st in np.linspace(0, len(plan.stations) - 1, n_stations).astype(int):
        pose = planned_pose(plan.stations.iloc[st], PlatformMount())
        for cam, res in render_rig(scene, rig, pose, RenderParams(), seed=seed + int(st)).items():
            truth = res.truth[res.truth.in_image].reset_index(drop=True)
            found = detect_targets(res.image, params)
            if len(found) == 0 or len(truth) == 0:
                continue
            d, j = cKDTree(found[["u_px", "v_px"]].to_numpy()).query(
                truth[["ue_px", "ve_px"]].to_numpy()
            )
            ok = d < 1.0
            t, det = truth[ok].reset_index(drop=True), found.iloc[j[ok]].reset_index(drop=True)
            idx = order[np.searchsorted(scene.target_id, t.target_id.to_numpy(), sorter=order)]
            r, tr = res.cam_from_world[:3, :3], res.cam_from_world[:3, 3]
            uv = det[["u_px", "v_px"]].to_numpy()
            camera = rig.intrinsics(cam)
            corrected = uv - centre_bias_px(
                camera.matrix,
                scene.centre_mm[idx] @ r.T + tr,
                scene.normal[idx] @ r.T,
                scene.radius_mm[idx],
                camera.dist,
            )
            e = uv - t[["uc_px", "vc_px"]].to_numpy()
            p = corrected - t[["u_px", "v_px"]].to_numpy()
            rows.append(
                pd.DataFrame(
                    {
                        "minor_d_px": 2 * det["semi_minor_px"],
                        "major_d_px": 2 * det["semi_major_px"],
                        "eu": e[:, 0],
                        "ev": e[:, 1],
                        "pu": p[:, 0],
                        "pv": p[:, 1],
                        "sigma": det["sigma_px"],
                        "cuu": det["cov_uu_px2"],
                        "cuv": det["cov_uv_px2"],
                        "cvv": det["cov_vv_px2"],
                        "edge_width_px": det["edge_width_px"],
                        "residual_px": det["residual_px"],
                    }
                )
            )
    return pd.concat(rows, ignore_index=True)


def z_rms(df: pd.DataFrame, cu: str, cv: str) -> float:
    """RMS of the whitened 2-D error per axis (sqrt(e^T C^-1 e / 2))."""
    det = df.cuu * df.cvv - df.cuv**2
    q = (df.cvv * df[cu] ** 2 - 2 * df.cuv * df[cu] * df[cv] + df.cuu * df[cv] ** 2) / det
    return float(np.sqrt(q.mean() / 2))


def table(profile: str, df: pd.DataFrame) -> None:
    print(f"\n{profile}: {len(df)} centres")
    print(
        "| minor diameter px | n | RMS err_c px | RMS err_p px | RMS sigma px | err_c / sigma"
        " | z (err_c) | z (err_p) | mean err_p u, v px |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    bins = pd.cut(df["minor_d_px"], BINS)
    for interval, g in df.groupby(bins, observed=True):
        if len(g) < 5:
            continue
        ee = float(np.sqrt(0.5 * (g.eu**2 + g.ev**2).mean()))
        ep = float(np.sqrt(0.5 * (g.pu**2 + g.pv**2).mean()))
        s = float(np.sqrt((g.sigma**2).mean()))
        print(
            f"| {interval} | {len(g)} | {ee:.4f} | {ep:.4f} | {s:.4f} | {ee / s:.2f} |"
            f" {z_rms(g, 'eu', 'ev'):.2f} | {z_rms(g, 'pu', 'pv'):.2f} |"
            f" {g.pu.mean():+.4f}, {g.pv.mean():+.4f} |"
        )
    print(
        f"| all | {len(df)} | {np.sqrt(0.5 * (df.eu**2 + df.ev**2).mean()):.4f} |"
        f" {np.sqrt(0.5 * (df.pu**2 + df.pv**2).mean()):.4f} |"
        f" {np.sqrt((df.sigma**2).mean()):.4f} | | {z_rms(df, 'eu', 'ev'):.2f} |"
        f" {z_rms(df, 'pu', 'pv'):.2f} | |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stations", type=int, default=4)
    ap.add_argument("--profiles", default="quick,full")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", default=None, help="folder for the per-centre tables (parquet)")
    args = ap.parse_args()
    for profile in args.profiles.split(","):
        df = measured(profile, args.stations, args.seed)
        if args.save:
            Path(args.save).mkdir(parents=True, exist_ok=True)
            df.to_parquet(Path(args.save) / f"centring_{profile}.parquet")
        table(profile, df)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
