"""Designed plans against reality (issue 20's proof), observation level, over seeds.

For each design target the product's own design is made exactly as `ivmp demo --target-u-mm U`
makes it (`flows.plan_design.plan_stage_params`: full resolution, the default sigma model and
plate campaign), and its prediction (`predicted_flatness_u_mm`) and campaign time are taken from
the plan stage's functions. Then each seed measures that plan through the real chain, without
rendering:

- the designed stations perturbed by platform positioning errors (2 mm, 0.05 deg per axis,
  `bench/accuracy.simulate`), the targets projected (`simulate_observations`, image centroids);
- centre noise drawn from the product's sigma model itself (`observation_sigma.centre_covariance`
  of each dot's planned ellipse: size and obliquity), with those sigmas and covariances stated to
  the adjustment as extraction states its own;
- the designed plate campaign (its number of views, a new view jitter per seed) projected with
  the plan's expected dot sigma (`plate_dot_sigma_px`) and calibrated as the calibrate stage
  does (OpenCV, with its covariance);
- `reconstruct`, the rig-constrained `adjust`, and the flatness stage's Monte Carlo with its
  defaults (`UncertaintyParams()`: the bias-corrected estimate, u, the 95 % interval).

Measured per target: the standard deviation and RMS over seeds of the flatness error (corrected
estimate minus the true panel's minimum zone), against the target (issue: at most 1.2x) and
against the prediction; how many 95 % intervals cover the truth (issue: at least 9 of 10); the
per-axis RMS sigma against the per-target error spread; and the model's acquisition time against
the simulators' physical clock driving the same stations (`bench/campaign_time.simulated_clock_s`;
issue: within 10 %). Seeds vary image noise, positioning and the plate views.

What this does not show: the sigma model itself against rendered images (that is
`bench/prediction.py --rendered`, on the default plan). Truth only scores; nothing of it
enters the chain.

Usage: .venv/bin/python bench/design_proof.py [--targets 0.003,0.002] [--seeds 1-10]
       [--scene configs/scenes/waves_6m.toml]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import Truth, calibration, simulate  # noqa: E402
from bench.campaign_time import simulated_clock_s  # noqa: E402
from flows.plan_design import plan_stage_params  # noqa: E402
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty  # noqa: E402
from ivmp_core.photogrammetry.adjust_params import AdjustParams  # noqa: E402
from ivmp_core.photogrammetry.bundle_adjustment import adjust  # noqa: E402
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams  # noqa: E402
from ivmp_core.photogrammetry.reconstruction import reconstruct  # noqa: E402
from ivmp_core.planning.campaign_time import campaign_time  # noqa: E402
from ivmp_core.planning.design_search import poses_of, replay_design  # noqa: E402
from ivmp_core.planning.network_design import predict  # noqa: E402
from ivmp_core.planning.observation_sigma import SigmaModel, centre_covariance  # noqa: E402
from ivmp_core.planning.plate_campaign import plate_dot_sigma_px  # noqa: E402
from ivmp_core.simulation.scene import build_scene  # noqa: E402
from tasks.stages.plan import one_blas_thread, plate_views_of  # noqa: E402


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def model_noisy(t: Truth, seed: int, model: SigmaModel) -> pd.DataFrame:
    """The observations with centre noise drawn from ``model``'s covariance of each dot's
    ellipse, and that sigma and covariance stated on the rows (as extraction states its own)."""
    obs = t.obs.copy()
    sig, cov = centre_covariance(
        obs["semi_major_px"].to_numpy(float),
        obs["semi_minor_px"].to_numpy(float),
        obs["angle_deg"].to_numpy(float),
        model,
    )
    z = np.random.default_rng(seed).standard_normal((len(obs), 2))
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), z)
    obs[["u_px", "v_px"]] = t.truth_uv + noise
    obs["sigma_px"] = sig
    obs["cov_uu_px2"], obs["cov_uv_px2"], obs["cov_vv_px2"] = (
        cov[:, 0, 0],
        cov[:, 0, 1],
        cov[:, 1, 1],
    )
    return obs


def measure(
    t: Truth, obs: pd.DataFrame, rig_s: object, cov_s: np.ndarray | None, on_the_job: bool
) -> dict:
    """One seed through reconstruct, adjust and the flatness stage's Monte Carlo, scored.
    ``on_the_job``: distortion self-calibrated in the adjustment, as a designed plan's run
    does (`adjust.refine_distortion`, plan stage v8)."""
    rec = reconstruct(obs, t.images, rig_s, ReconstructParams())  # type: ignore[arg-type]
    r = adjust(
        obs,
        t.images,
        rig_s,
        rec.poses,
        rec.tracks,
        rec.points,
        t.bars,
        AdjustParams(refine_distortion=on_the_job),
        cov_s,  # type: ignore[arg-type]
    )
    tracks = rec.tracks
    truth_of = pd.Series(t.truth_id[tracks["obs_index"].to_numpy()], index=tracks.index)
    major = truth_of.groupby(tracks["target_id"].astype(str)).agg(lambda s: s.mode().iloc[0])
    ids = major.loc[r.points3d["target_id"].astype(str)].to_numpy()
    panel = np.isin(ids, t.panel_ids)
    est = r.points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()[panel]
    sig = r.points3d[["sx_mm", "sy_mm", "sz_mm"]].to_numpy()[panel]
    idx = np.repeat(3 * np.flatnonzero(panel), 3) + np.tile(np.arange(3), int(panel.sum()))
    cov = np.asarray(r.covariance_mm2)[np.ix_(idx, idx)]
    fu = flatness_uncertainty(est, UncertaintyParams(), covariance_mm2=cov).get("all", "exact")
    true = np.stack([t.xyz[int(i)] for i in ids[panel]])
    # rigid fit of the truth onto the estimate: errors in the estimate's (antenna) frame
    cp, cq = true.mean(0), est.mean(0)
    u, _, vt = np.linalg.svd((true - cp).T @ (est - cq))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    err = est - ((true - cp) @ (u @ d @ vt) + cq)
    lo, hi = fu.ci95_mm
    return {
        "err_mm": fu.corrected_mm - t.flatness_mm,
        "u_mm": fu.u_mm,
        "covered": bool(lo <= t.flatness_mm <= hi),
        "ids": ids[panel],
        "err": err,
        "sig": sig,
        "n_obs": len(obs),
    }


def prove(target: float | None, scene_file: str | None, seeds: list[int]) -> dict:
    t0 = time.perf_counter()
    params = plan_stage_params(
        argparse.Namespace(scene=scene_file, set=[], target_u_mm=target)
    )  # the design, as `ivmp demo --target-u-mm U` makes it
    scene = build_scene(params.scene)
    plan, views, _ = replay_design(scene, params.rig, params.plan, params.views)
    with one_blas_thread():
        pred = predict(
            scene, params.rig, poses_of(plan.stations), params.predict, params.plate, views
        )
    n_views = plate_views_of(params.model_copy(update={"views": views}))
    ct = campaign_time(plan.stations, params.kinematics, n_views)
    predicted_acq = ct.total_s - ct.breakdown["calibrating"]
    clock = simulated_clock_s(plan.stations)
    plate_sigma = plate_dot_sigma_px(params.rig, params.plate, views, params.predict)
    label = "default plan" if target is None else f"target {target:g} mm"
    print(
        f"{label}: {len(plan.stations)} stations, {n_views} plate views, predicted u "
        f"{pred.flatness_u_mm:.5f} mm, design + prediction {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
        flush=True,
    )
    runs = []
    for seed in seeds:
        t1 = time.perf_counter()
        t = simulate(params.scene, seed, True, stations=plan.stations, rig=params.rig)
        obs = model_noisy(t, 200 + seed, params.predict.sigma)
        rig_s, cov_s = calibration(params.rig, seed, views, params.plate, plate_sigma)
        m = measure(t, obs, rig_s, cov_s, params.predict.free_distortion)
        runs.append(m)
        print(
            f"RUN {label} seed {seed}: error {m['err_mm'] * 1000:+.2f} um, u "
            f"{m['u_mm'] * 1000:.2f} um, covered {m['covered']}, {m['n_obs']} observations, "
            f"{time.perf_counter() - t1:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    errs = np.array([m["err_mm"] for m in runs])
    by_target: dict[int, list[np.ndarray]] = {}
    for m in runs:
        for tid, e in zip(m["ids"], m["err"], strict=True):
            by_target.setdefault(int(tid), []).append(e)
    spread = np.array([np.std(v, axis=0, ddof=1) for v in by_target.values() if len(v) >= 3])
    sig = np.concatenate([m["sig"] for m in runs])
    return {
        "label": label,
        "target": target,
        "stations": len(plan.stations),
        "views": n_views,
        "pred_u": pred.flatness_u_mm,
        "std": float(np.std(errs, ddof=1)),
        "rms": float(np.sqrt(np.mean(errs**2))),
        "mean": float(errs.mean()),
        "u": float(np.mean([m["u_mm"] for m in runs])),
        "covered": sum(m["covered"] for m in runs),
        "n": len(runs),
        "axis": np.sqrt((sig**2).mean(0)) / np.sqrt((spread**2).mean(0)),
        "pred_acq": predicted_acq,
        "clock": clock,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default="0.003,0.002", help="comma list; 'none': the default plan")
    ap.add_argument("--seeds", default="1-10", help="first-last (inclusive)")
    ap.add_argument("--scene", default=None, help="scene TOML (default: the default scene)")
    args = ap.parse_args()
    seeds = _seeds(args.seeds)
    rows = [
        prove(None if t == "none" else float(t), args.scene, seeds) for t in args.targets.split(",")
    ]
    print(f"\nscene {args.scene or 'default'}, seeds {args.seeds}, observation level\n")
    print(
        "| plan | stations / plate views | predicted u mm | std of error mm | std / target | "
        "std / predicted | RMS error mm | mean error mm | mean stated u mm | covered (95 %) | "
        "sigma / spread x y z | predicted acq. s | clock s | predicted / clock |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        tgt = f"{r['std'] / r['target']:.2f}" if r["target"] else "-"
        ax = " / ".join(f"{v:.2f}" for v in r["axis"])
        print(
            f"| {r['label']} | {r['stations']} / {r['views']} | {r['pred_u']:.5f} | "
            f"{r['std']:.5f} | {tgt} | {r['std'] / r['pred_u']:.2f} | {r['rms']:.5f} | "
            f"{r['mean']:+.5f} | {r['u']:.5f} | {r['covered']} of {r['n']} | {ax} | "
            f"{r['pred_acq']:.1f} | {r['clock']:.1f} | {r['pred_acq'] / r['clock']:.3f} |"
        )
    n = len(seeds)
    print(
        f"\n(issue: std <= 1.2x target, >= 9 of 10 covered, time within 10 %; a std from {n} "
        f"seeds is itself uncertain by +-{100 / np.sqrt(2 * max(n - 1, 1)):.0f} %)"
    )


if __name__ == "__main__":
    main()
