"""Why are the reported sigmas what they are? Diagnostics of stored rendered runs against truth.

    .venv/bin/python bench/sigma_check.py --store DIR RUN [RUN ...] [--refit] [--floor]

For full-resolution demo runs of one scene (e.g. `ivmp demo --seed N --store DIR`, N = 1..5)
prints, reading the truth the simulator stored (a bench may; no stage does):

1. per run and pooled: reported sigma / actual error per axis (antenna frame: x along, y across
   in the plane, z the normal), after the rigid alignment of bench/accuracy.py;
2. whether the errors are a per-target systematic: the inter-run correlation of each target's
   error and the RMS of its mean over the runs against the iid expectation;
3. the smooth part of the errors (quadratic over the panel) against what the covariance
   predicts for that part, and the rough remainder likewise;
4. extraction against the true image centroids: per-image and radial mean error, error and
   sigma_px by ellipse size, and the adjustment's eccentricity prediction against the truth;
5. with `--refit`: the adjustment rerun on the stored tables with one constant sigma_px
   (the baseline weighting) beside the extracted sigma_px;
6. with `--floor`: what limits the flatness spread over seeds. Each run is re-adjusted with its
   plate calibration (as the product does) and with the simulator's true rig (no calibration
   error at all, a bench-only experiment); for both, the flatness error against the truth, the
   Monte Carlo spread u_mc the covariance predicts for the flatness (the product's 1000 draws),
   and the bending of the z errors along the panel (ends against middle, fitted) against the
   sd the covariance predicts for it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import rendered_errors  # noqa: E402
from tasks.storage.covariance_table import read_points_covariance  # noqa: E402
from tasks.storage.store import Store  # noqa: E402

AXES = "xyz"


def _errors(store: Store, run: dict, p3: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(errors, truth positions) per point, indexed by true target id (bench/accuracy.py's
    alignment and matching)."""
    err, ids, truth = rendered_errors(store, run, p3)
    return pd.DataFrame(err, index=ids, columns=list(AXES)), truth.loc[ids]


def _ratio_row(label: str, err: np.ndarray, sig: np.ndarray) -> str:
    rmse = np.sqrt((err**2).mean(0))
    ratio = np.sqrt((sig**2).mean(0)) / rmse
    return (
        f"{label:<28} RMSE {' / '.join(f'{v:.4f}' for v in rmse)} mm   sigma/RMSE "
        f"{' / '.join(f'{v:.2f}' for v in ratio)}"
    )


def _quadratic_projector(pos: pd.DataFrame) -> np.ndarray:
    """Projector on quadratic surfaces over the panel's two longest world extents."""
    span = pos.max() - pos.min()
    a, b = (pos[c].to_numpy() for c in span.sort_values().index[1:])
    a, b = (a - a.mean()) / 1e3, (b - b.mean()) / 1e3
    basis = np.c_[np.ones_like(a), a, b, a * a, a * b, b * b]
    return basis @ np.linalg.pinv(basis)


def _extraction(store: Store, run: dict) -> pd.DataFrame:
    """Used observations matched to the simulator's true image centroids."""
    acquire = Path(store.ref_from_run(run, "acquire").dir)
    truth = pd.read_parquet(acquire / "truth_image_points.parquet")
    truth = truth[truth["in_image"]]
    obs = pd.read_parquet(Path(store.ref_from_run(run, "extract").dir) / "observations.parquet")
    res = pd.read_parquet(Path(store.ref_from_run(run, "adjust").dir) / "residuals.parquet")
    res = res[res["used"]].reset_index(drop=True)
    used = obs.iloc[res["obs_index"].to_numpy()].reset_index(drop=True)
    parts = []
    for image_id, rows in used.groupby("image_id").groups.items():
        t = truth[truth["image_id"] == image_id]
        dist, k = cKDTree(t[["uc_px", "vc_px"]].to_numpy()).query(
            used.loc[rows, ["u_px", "v_px"]].to_numpy()
        )
        m = t.iloc[k]
        measured = used.loc[rows, ["u_px", "v_px"]].to_numpy()
        centroid = m[["uc_px", "vc_px"]].to_numpy()
        bias_true = centroid - m[["u_px", "v_px"]].to_numpy()
        bias_pred = res.loc[rows, ["eccentricity_du_px", "eccentricity_dv_px"]].to_numpy()
        parts.append(
            pd.DataFrame(
                {
                    "image_id": image_id,
                    "target_id": res.loc[rows, "target_id"].to_numpy(),
                    "u": centroid[:, 0],
                    "v": centroid[:, 1],
                    "eu": measured[:, 0] - centroid[:, 0],
                    "ev": measured[:, 1] - centroid[:, 1],
                    "ecc_eu": bias_pred[:, 0] - bias_true[:, 0],
                    "ecc_ev": bias_pred[:, 1] - bias_true[:, 1],
                    "semi_major_px": used.loc[rows, "semi_major_px"].to_numpy(),
                    "semi_minor_px": used.loc[rows, "semi_minor_px"].to_numpy(),
                    "angle_rad": np.radians(used.loc[rows, "angle_deg"].to_numpy()),
                    "cov_uu": used.loc[rows, "cov_uu_px2"].to_numpy(),
                    "cov_uv": used.loc[rows, "cov_uv_px2"].to_numpy(),
                    "cov_vv": used.loc[rows, "cov_vv_px2"].to_numpy(),
                    "sigma_px": used.loc[rows, "sigma_px"].to_numpy(),
                    "dist": dist,
                }
            )
        )
    df = pd.concat(parts, ignore_index=True)
    return df[df["dist"] < 1.0]


def _refit(
    store: Store,
    run: dict,
    constant: bool,
    true_rig: bool = False,
    observations: Callable[[pd.DataFrame], pd.DataFrame] | None = None,
    params_update: dict | None = None,
) -> tuple[pd.DataFrame, np.ndarray]:
    """(points3d, covariance) of the adjustment rerun on the stored tables; `constant`: one
    sigma_px for all; `true_rig`: the simulator's cameras instead of the run's calibration;
    `observations`: a replacement of the stored observations (bench/noise_structure.py);
    `params_update`: adjust parameters changed from the run's."""
    from flows.inspection_config import InspectionConfig
    from ivmp_core.photogrammetry.bundle_adjustment import adjust
    from tasks.storage.stage_outputs import adjust_inputs

    refs = {
        n: store.ref_from_run(run, n) for n in ("acquire", "calibrate", "extract", "reconstruct")
    }
    given = adjust_inputs(store, refs)
    obs = given.observations if observations is None else observations(given.observations)
    if constant:
        obs = obs.assign(sigma_px=float(np.median(obs["sigma_px"])))
    cfg = InspectionConfig.model_validate(run["config"])
    params = cfg.adjust.params().model_copy(update=params_update or {})
    result = adjust(
        obs,
        given.images,
        cfg.rig if true_rig else given.rig,
        given.recon_poses,
        given.tracks,
        given.recon_points,
        cfg.scale_bars(),
        params,
        None if true_rig else given.rig_covariance,
    )
    return result.points3d, result.covariance_mm2


def _bending(pos: pd.DataFrame, err_z: np.ndarray, cov_z: np.ndarray) -> tuple[float, float]:
    """(fitted, predicted sd) of the z errors' bending along the panel, um: the coefficient of
    a^2 in a quadratic surface, a along the panel's longest extent scaled to [-1, 1] (so it is
    the deflection of the ends against the middle)."""
    span = pos.max() - pos.min()
    a, b = (pos[c].to_numpy() for c in span.sort_values().index[:0:-1])
    a, b = (2 * (v - v.min()) / np.ptp(v) - 1 for v in (a, b))
    pinv = np.linalg.pinv(np.c_[np.ones_like(a), a, b, a * a, a * b, b * b])[3]
    return 1e3 * float(pinv @ err_z), 1e3 * float(np.sqrt(pinv @ cov_z @ pinv))


def _floor(store: Store, runs: dict[str, dict]) -> None:
    from ivmp_core.flatness.minimum_zone import minimum_zone
    from ivmp_core.flatness.uncertainty import flatness_uncertainty

    errors: dict[str, list[float]] = {"plate calibration": [], "true rig": []}
    for rid, run in runs.items():
        cells = []
        for label, true_rig in (("plate calibration", False), ("true rig", True)):
            p3, cov = _refit(store, run, False, true_rig)
            err, pos = _errors(store, run, p3)
            est = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
            flat_err = (
                minimum_zone(est).flatness_mm - minimum_zone(est - err.to_numpy()).flatness_mm
            )
            u_mc = flatness_uncertainty(est, covariance_mm2=cov).get().u_mc_mm
            bend, bend_sd = _bending(pos, err["z"].to_numpy(), cov[2::3, 2::3])
            errors[label].append(flat_err)
            cells.append(
                f"{label}: flatness err {flat_err:+.4f} u_mc {u_mc:.4f} mm, bending "
                f"{bend:+.2f} (sd {bend_sd:.2f}) um"
            )
        print(f"{rid}  " + " | ".join(cells))
    for label, e in errors.items():
        print(f"{label}: flatness error std over the runs {np.std(e, ddof=1):.4f} mm")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--store", required=True)
    ap.add_argument("--refit", action="store_true", help="also re-adjust with constant sigma_px")
    ap.add_argument("--floor", action="store_true", help="also: what limits the seed spread")
    args = ap.parse_args()
    store = Store(args.store)
    runs = {r: store.read_run(r) for r in args.runs}

    print("## 1. reported sigma / actual error (antenna frame: x along, y across, z normal)")
    errs, sigs, poss = {}, {}, {}
    for rid, run in runs.items():
        p3 = pd.read_parquet(Path(store.ref_from_run(run, "adjust").dir) / "points3d.parquet")
        errs[rid], poss[rid] = _errors(store, run, p3)
        sigs[rid] = p3[["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
        print(_ratio_row(rid, errs[rid].to_numpy(), sigs[rid]))
    all_err = np.vstack([e.to_numpy() for e in errs.values()])
    print(_ratio_row("pooled", all_err, np.vstack(list(sigs.values()))))

    if len(runs) > 1:
        print("\n## 2. per-target systematic over the runs")
        table = pd.concat(errs, axis=1)
        for ax in AXES:
            m = table.xs(ax, axis=1, level=1)
            rms = float(np.sqrt((m**2).mean().mean()))
            corr = np.corrcoef(m.fillna(0.0).to_numpy().T)
            off = (corr.sum() - len(corr)) / (len(corr) * (len(corr) - 1))
            print(
                f"{ax}: mean of a target over runs {np.sqrt((m.mean(axis=1) ** 2).mean()):.5f} "
                f"mm (iid {rms / np.sqrt(m.shape[1]):.5f}); inter-run correlation {off:+.3f}"
            )

    print("\n## 3. smooth (quadratic over the panel) and rough parts: actual vs covariance")
    for rid, run in runs.items():
        adj = Path(store.ref_from_run(run, "adjust").dir)
        p3 = pd.read_parquet(adj / "points3d.parquet")
        cov = read_points_covariance(
            adj,
            lambda schema, adj=adj: pd.read_parquet(adj / f"{schema.name}.parquet"),
            p3["target_id"].astype(str).tolist(),
        )
        cov = cov if isinstance(cov, np.ndarray) else cov.dense()
        proj = _quadratic_projector(poss[rid])
        cells = []
        for k, ax in enumerate(AXES):
            e = errs[rid][ax].to_numpy()
            c = cov[k::3, k::3]
            smooth, total = np.mean((proj @ e) ** 2), np.mean(e**2)
            c_smooth, c_total = np.trace(proj @ c @ proj.T) / len(e), np.trace(c) / len(e)
            cells.append(
                f"{ax} smooth {np.sqrt(smooth):.4f}/{np.sqrt(c_smooth):.4f} rough "
                f"{np.sqrt(total - smooth):.4f}/{np.sqrt(c_total - c_smooth):.4f}"
            )
        print(f"{rid}  (actual/predicted mm)  " + " | ".join(cells))

    print("\n## 4. extraction against the true image centroids")
    for rid, run in runs.items():
        df = _extraction(store, run)
        per_image = df.groupby("image_id")[["eu", "ev"]].mean()
        iid = np.sqrt((df["eu"] ** 2).mean() / df.groupby("image_id").size().mean())
        rows = [
            f"{rid}: error {np.sqrt((df.eu**2).mean()):.4f} / {np.sqrt((df.ev**2).mean()):.4f} "
            f"px (u / v); per-image mean {np.sqrt((per_image.eu**2).mean()):.4f} / "
            f"{np.sqrt((per_image.ev**2).mean()):.4f} (iid {iid:.4f}); eccentricity prediction "
            f"error {np.sqrt((df.ecc_eu**2).mean()):.4f} / {np.sqrt((df.ecc_ev**2).mean()):.4f}"
        ]
        edges = np.quantile(df["semi_major_px"], [0.0, 1 / 3, 2 / 3, 1.0])
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            s = (df["semi_major_px"] >= lo) & (df["semi_major_px"] <= hi)
            err = np.sqrt(0.5 * (df.eu[s] ** 2 + df.ev[s] ** 2).mean())
            rows.append(
                f"    semi-major {lo:5.1f}-{hi:5.1f} px: error {err:.4f} px, "
                f"sigma_px {np.sqrt((df.sigma_px[s] ** 2).mean()):.4f}"
            )
        # Along each ellipse's own axes: the error, extraction's covariance, and one sigma.
        c, s_ = np.cos(df["angle_rad"]), np.sin(df["angle_rad"])
        along = {
            "major": (
                df.eu * c + df.ev * s_,
                df.cov_uu * c * c + 2 * df.cov_uv * c * s_ + df.cov_vv * s_ * s_,
            ),
            "minor": (
                -df.eu * s_ + df.ev * c,
                df.cov_uu * s_ * s_ - 2 * df.cov_uv * c * s_ + df.cov_vv * c * c,
            ),
        }
        ratio = df["semi_major_px"] / df["semi_minor_px"]
        for lo, hi in ((1.0, 1.3), (1.3, 2.0), (2.0, 100.0)):
            s = (ratio >= lo) & (ratio < hi)
            cells = [
                f"{k} {np.sqrt((e[s] ** 2).mean()):.4f} (cov {np.sqrt(v[s].mean()):.4f})"
                for k, (e, v) in along.items()
            ]
            rows.append(
                f"    axis ratio {lo:.1f}-{hi:.1f}: n {int(s.sum())}, error along "
                + ", ".join(cells)
                + f", one sigma_px {np.sqrt((df.sigma_px[s] ** 2).mean()):.4f}"
            )
        print("\n".join(rows))

    if args.refit:
        print("\n## 5. re-adjusted: extracted sigma_px vs one constant sigma_px")
        for constant in (False, True):
            e_all, s_all = [], []
            for run in runs.values():
                p3, _ = _refit(store, run, constant)
                e, _ = _errors(store, run, p3)
                e_all.append(e.to_numpy())
                s_all.append(p3[["sx_mm", "sy_mm", "sz_mm"]].to_numpy())
            label = "constant sigma_px" if constant else "extracted sigma_px"
            print(_ratio_row(label, np.vstack(e_all), np.vstack(s_all)))
    if args.floor:
        print("\n## 6. flatness spread: plate calibration vs the true rig (re-adjusted)")
        _floor(store, runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
