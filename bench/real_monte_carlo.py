"""A Monte Carlo of a stored real run's flatness u, for `bench/real_panel.py` (not a script).

The run's adjusted solution is the truth of the simulation: each observation the final
adjustment used is replaced by its own adjusted projection (measured, eccentricity-corrected
centre minus its residual) plus Gaussian noise of the covariance the run's uncertainty assumes
(sigma0^2 times extraction's 2x2 centre covariance), and the draw is adjusted again by IVMP's own
`adjust` with the run's parameters (self-calibration of intrinsics, distortion and relative pose,
scale free, robust loss, rejection), started from the truth; only the eccentricity passes and
the covariance are left out, since the synthetic centres carry no eccentricity. Each draw's
minimum-zone flatness of the run's on-surface targets, after a similarity onto the truth (a
scale-free run's size is nominal), gives the actual spread at this geometry under that noise
model, against the u the run reported. What it cannot see: noise that is not as modelled
(correlated between images, a wrong sigma shape) and errors both the truth and the draws share
(the calibration model itself); the split halves see the first, neither sees the second.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.flatness.comparison import fit_similarity
from ivmp_core.flatness.evaluation import evaluate_flatness
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.bundle_adjustment import adjust


def _truth(dirs: dict[str, Path]) -> dict[str, Any]:
    adj = dirs["adjust"]
    summary = json.loads((adj / "adjust_summary.json").read_text())
    manifest = json.loads((adj / "manifest.json").read_text())
    res = pd.read_parquet(adj / "residuals.parquet")
    res = res[res["used"]].reset_index(drop=True)
    obs = pd.read_parquet(dirs["extract"] / "observations.parquet").iloc[res["obs_index"]]
    # The adjusted projection: the corrected measurement minus its residual.
    u = obs["u_px"].to_numpy() - res["eccentricity_du_px"].fillna(0.0).to_numpy() - res["du_px"]
    v = obs["v_px"].to_numpy() - res["eccentricity_dv_px"].fillna(0.0).to_numpy() - res["dv_px"]
    obs = obs.assign(u_px=u.to_numpy(), v_px=v.to_numpy()).reset_index(drop=True)
    points = pd.read_parquet(adj / "points3d.parquet")
    poses = pd.read_parquet(adj / "adjusted_poses.parquet").assign(registered=True)
    return {
        "obs": obs,
        "tracks": pd.DataFrame(
            {"obs_index": np.arange(len(obs)), "target_id": res["target_id"].to_numpy()}
        ),
        "images": pd.read_parquet(dirs["acquire"] / "images.parquet"),
        "rig": Rig.model_validate(summary["rig_used"]),
        "sigma0": float(summary["sigma0"]),
        "params": AdjustParams.model_validate(manifest["parameters"]["adjust"]),
        "poses": poses,
        "points": points,
    }


def _noise(obs: pd.DataFrame, sigma0: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) px draws of N(0, sigma0^2 C) with C each row's 2x2 centre covariance (sigma_px^2
    isotropic where C is not positive definite)."""
    a, b, c = (obs[k].to_numpy(dtype=float) for k in ("cov_uu_px2", "cov_uv_px2", "cov_vv_px2"))
    s2 = obs["sigma_px"].to_numpy(dtype=float) ** 2
    ok = np.isfinite(a + b + c) & (a > 0) & (a * c - b * b > 1e-12 * a * c)
    a, b, c = np.where(ok, a, s2), np.where(ok, b, 0.0), np.where(ok, c, s2)
    l11 = np.sqrt(a)
    l21 = b / l11
    l22 = np.sqrt(c - l21**2)
    z = rng.standard_normal((len(obs), 2))
    return sigma0 * np.column_stack([l11 * z[:, 0], l21 * z[:, 0] + l22 * z[:, 1]])


def monte_carlo(dirs: dict[str, Path], draws: int, seed: int) -> dict[str, Any]:
    """See the module doc; ``draws`` adjustments, noise from ``seed``."""
    t = _truth(dirs)
    params = t["params"].model_copy(update={"eccentricity_passes": 0, "compute_covariance": False})
    truth = t["points"].set_index("target_id")
    on = truth.index[truth["on_surface"].to_numpy(bool)]
    x0 = truth.loc[on, ["x_mm", "y_mm", "z_mm"]].to_numpy()
    f0 = evaluate_flatness(x0).flatness_mm
    start = t["points"][["target_id", "x_mm", "y_mm", "z_mm"]]
    rng = np.random.default_rng(seed)
    flats, rms, seconds = [], [], []
    for k in range(draws):
        obs = t["obs"].copy()
        obs[["u_px", "v_px"]] = obs[["u_px", "v_px"]].to_numpy() + _noise(obs, t["sigma0"], rng)
        t0 = time.perf_counter()
        r = adjust(obs, t["images"], t["rig"], t["poses"], t["tracks"], start, [], params)
        seconds.append(time.perf_counter() - t0)
        p = r.points3d.set_index("target_id").reindex(on)
        x = p[["x_mm", "y_mm", "z_mm"]].to_numpy()
        ok = np.isfinite(x).all(axis=1)
        fit = fit_similarity(x[ok], x0[ok])
        flats.append(evaluate_flatness(fit.apply(x[ok])).flatness_mm)
        rms.append(fit.rmse_mm)
        print(f"  Monte Carlo draw {k + 1}/{draws}: {seconds[-1]:.1f} s", file=sys.stderr)
    f = np.array(flats)
    sig = truth.loc[on, ["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    return {
        "draws": draws,
        "sigma0": t["sigma0"],
        "truth_flatness": f0,
        "flatness_mean": float(f.mean()),
        "flatness_std": float(f.std(ddof=1)),
        "bias": float(f.mean() - f0),
        "point_rms": np.sqrt(np.mean(np.array(rms) ** 2, axis=0)),
        "reported_point_sigma": np.sqrt(np.mean(sig**2, axis=0)),
        "seconds": float(np.median(seconds)),
    }


def print_monte_carlo(out: dict[str, Any], reported: dict[str, Any]) -> None:
    u, u_mc = reported.get("flatness_u_mm") or np.nan, reported.get("flatness_u_mc_mm") or np.nan
    p, s = out["point_rms"], out["reported_point_sigma"]
    print(
        f"\n6. Monte Carlo of the real run's flatness: {out['draws']} draws, noise sigma0 "
        f"{out['sigma0']:.2f} x extraction's 2x2 covariance, IVMP's adjust with the run's "
        f"parameters (no eccentricity passes); truth = the run's solution, flatness "
        f"{out['truth_flatness']:.4f} (relative units)"
    )
    print("| figure | Monte Carlo (actual) | reported by the run | reported / actual |")
    print("|---|---|---|---|")
    print(
        f"| flatness spread (std) | {out['flatness_std']:.4f} | u {u:.4f} (u_mc {u_mc:.4f}) | "
        f"{u / out['flatness_std']:.2f} ({u_mc / out['flatness_std']:.2f}) |"
    )
    print(
        f"| noise bias of the flatness | {out['bias']:+.4f} | "
        f"{reported.get('flatness_bias_mm') or np.nan:+.4f} | "
        f"{(reported.get('flatness_bias_mm') or np.nan) / out['bias']:.2f} |"
    )
    print(
        f"| point RMS x / y / z (after similarity) | {p[0]:.4f} / {p[1]:.4f} / {p[2]:.4f} | "
        f"RMS sigma {s[0]:.4f} / {s[1]:.4f} / {s[2]:.4f} | "
        f"{s[0] / p[0]:.2f} / {s[1] / p[1]:.2f} / {s[2] / p[2]:.2f} |"
    )
    print(f"median seconds per draw {out['seconds']:.1f}")
