"""Which part of the rendered centring error does the covariance miss? Re-adjusted variants.

    .venv/bin/python bench/noise_structure.py --store DIR [--store DIR ...] [--runs N]

For the full-chain demo runs stored in each DIR (`bench/coverage_rendered.py --store DIR`), every
observation is matched to the simulator's true image centroid (a bench may read the truth; no
stage does) and the adjustment is rerun on the stored tables with its observations replaced:

* real: the extracted centres as stored (the product's input);
* gauss: the true centroid plus a draw from extraction's own 2x2 covariance (what the
  covariance assumes: the baseline, honest by construction);
* shuffled: the real errors, whitened by their covariance, permuted among the observations and
  recoloured (their distribution kept, any structure over the image or the target destroyed);
* no radial mean: the real errors less their mean radial component in bins of image radius and
  dot size (fitted on the truth: an experiment, not a correction).

Each is adjusted with the simulator's true rig (no calibration error at all); `real` also with
the run's plate calibration (as the product adjusts) and with the plate calibration and the
distortion self-calibrated on the job (`adjust.refine_distortion`). Per variant, pooled over the
runs: mean (e_z / s_z)^2 of the panel normals (1 = honest; above 1 the sigmas are understated),
the bending of the z errors along the panel (ends against middle, `sigma_check._bending`) as
its mean and its RMS over the covariance's sd, and the spread of the raw minimum-zone error
over the covariance's Monte Carlo u (`flatness_uncertainty`'s u_mc).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.sigma_check import _bending, _errors, _refit  # noqa: E402
from flows.inspection_config import InspectionConfig  # noqa: E402
from ivmp_core.flatness.minimum_zone import minimum_zone  # noqa: E402
from ivmp_core.flatness.uncertainty import flatness_uncertainty  # noqa: E402
from tasks.storage.store import Store  # noqa: E402

VARIANTS = (
    ("real", "true rig"),
    ("gauss", "true rig"),
    ("shuffled", "true rig"),
    ("no radial mean", "true rig"),
    ("real", "plate calibration"),
    ("real", "plate + distortion on the job"),
)


def _true_centroids(obs: pd.DataFrame, acquire_dir: Path) -> np.ndarray:
    """(n, 2) the true image centroid of each observation (NaN where none is within 1 px)."""
    truth = pd.read_parquet(acquire_dir / "truth_image_points.parquet")
    truth = truth[truth["in_image"]]
    out = np.full((len(obs), 2), np.nan)
    for image_id, rows in obs.groupby("image_id").indices.items():
        t = truth[truth["image_id"] == image_id]
        dist, k = cKDTree(t[["uc_px", "vc_px"]].to_numpy()).query(
            obs[["u_px", "v_px"]].to_numpy()[rows]
        )
        ok = dist < 1.0
        out[rows[ok]] = t[["uc_px", "vc_px"]].to_numpy()[k[ok]]
    return out


def _replaced(obs: pd.DataFrame, centroid: np.ndarray, variant: str, cx_cy: tuple, seed: int):
    """The observations with their centres replaced as ``variant`` says."""
    m = np.isfinite(centroid[:, 0])
    cov = np.stack(
        [
            np.stack([obs["cov_uu_px2"], obs["cov_uv_px2"]], 1),
            np.stack([obs["cov_uv_px2"], obs["cov_vv_px2"]], 1),
        ],
        1,
    )[m]
    real = obs[["u_px", "v_px"]].to_numpy()[m] - centroid[m]
    rng = np.random.default_rng(seed)
    if variant == "gauss":
        err = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal(real.shape))
    elif variant == "shuffled":
        chol = np.linalg.cholesky(cov)
        white = np.linalg.solve(chol, real[..., None])[..., 0]
        err = np.einsum("nij,nj->ni", chol, white[rng.permutation(len(white))])
    elif variant == "no radial mean":
        d = centroid[m] - np.asarray(cx_cy)
        radius = np.hypot(d[:, 0], d[:, 1])
        unit = d / radius[:, None]
        size = obs["semi_major_px"].to_numpy()[m]
        key = 10 * np.digitize(radius, [500, 1000, 1500, 2000, 2500, 3000]) + np.digitize(
            size, [5, 8, 12]
        )
        radial = (real * unit).sum(1)
        err = real - pd.Series(radial).groupby(key).transform("mean").to_numpy()[:, None] * unit
    else:
        err = real
    out = obs.copy()
    out.loc[m, ["u_px", "v_px"]] = centroid[m] + err
    return out


def _score(store: Store, run: dict, variant: str, rig_kind: str) -> dict[str, float]:
    cfg = InspectionConfig.model_validate(run["config"])
    acquire_dir = Path(store.ref_from_run(run, "acquire").dir)
    cam = cfg.rig.main

    def replaced(obs: pd.DataFrame) -> pd.DataFrame:
        centroid = _true_centroids(obs, acquire_dir)
        return _replaced(obs, centroid, variant, (cam.cx_px, cam.cy_px), int(cfg.scene.seed))

    on_the_job = rig_kind == "plate + distortion on the job"
    p3, cov = _refit(
        store,
        run,
        False,
        rig_kind == "true rig",
        observations=replaced,
        params_update={"refine_distortion": True} if on_the_job else None,
    )
    err, pos = _errors(store, run, p3)
    est = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
    flat_err = minimum_zone(est).flatness_mm - minimum_zone(est - err.to_numpy()).flatness_mm
    bend, bend_sd = _bending(pos, err["z"].to_numpy(), cov[2::3, 2::3])
    return {
        "ms_z": float(np.mean((err["z"].to_numpy() / p3["sz_mm"].to_numpy()) ** 2)),
        "bend_um": bend,
        "bend_sd_um": bend_sd,
        "flat_err_um": 1e3 * flat_err,
        "u_mc_um": 1e3 * flatness_uncertainty(est, covariance_mm2=cov).get().u_mc_mm,
    }


def _stored_runs(root: Path, limit: int) -> list[tuple[Store, dict]]:
    store = Store(root / "store" if (root / "store").is_dir() else root)
    runs = []
    for rid in sorted(store.list_runs()):
        run = store.read_run(rid)
        if run.get("status") == "complete" and run.get("from_stage") in (None, "plan"):
            runs.append((store, run))
    return runs[:limit]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", action="append", required=True, type=Path)
    ap.add_argument("--runs", type=int, default=1000, help="at most this many runs per store")
    args = ap.parse_args()
    runs = [r for root in args.store for r in _stored_runs(root, args.runs)]
    print(
        f"{len(runs)} runs; per variant, pooled: mean (e_z/s_z)^2 (1 honest) | bending mean, um |"
        " bending RMS / sd | raw flatness error sd / mean u_mc"
    )
    print("| centres | rig | (e_z/s_z)^2 | bending mean | bending RMS / sd | spread / u_mc |")
    print("|---|---|---|---|---|---|")
    for variant, rig_kind in VARIANTS:
        rows = []
        for store, run in runs:
            rows.append(_score(store, run, variant, rig_kind))
            print(
                f"  {run['config']['scene']['seed']} {variant}, {rig_kind}: {rows[-1]}", flush=True
            )
        d = pd.DataFrame(rows)
        print(
            f"| {variant} | {rig_kind} | {d.ms_z.mean():.2f} | {d.bend_um.mean():+.2f} | "
            f"{np.sqrt((d.bend_um**2).mean() / (d.bend_sd_um**2).mean()):.2f} | "
            f"{d.flat_err_um.std(ddof=1) / d.u_mc_um.mean():.2f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
