"""Prediction against reality (issue 20): the plan's predicted flatness uncertainty and per-point
sigmas against the measured spread over seeds, observation level.

Each seed runs bench/accuracy.py's chain on the default scene: the planned stations perturbed by
platform positioning errors (2 mm, 0.05 deg), the targets projected with 0.014 px of centre
noise (`simulate_observations`, no rendering), a simulated plate calibration (16 views, 0.02 px
per dot) with its covariance, reconstruction and the rig-constrained adjustment. Seeds vary the
image noise, the positioning and the plate views. Measured: the standard deviation over seeds
of the flatness error (exact minimum zone of the result minus the true panel's) and, per axis,
the RMS over targets of the per-target error spread (rigid alignment to truth per seed).
Predicted (before any image, `network_design.predict`, the same noise levels): u and sigmas.

Nothing was tuned on these seeds: the prediction's only inputs are the plan, the sigma levels
and the plate campaign.

Usage: .venv/bin/python bench/prediction.py [--seeds 20]

Rendered runs (`--rendered STORE`: the store root of `bench/coverage_rendered.py --store DIR`,
i.e. DIR/store, or of any `ivmp demo --store`): per stored demo run, the plan's predicted u
(what the plan stage would now say for that run's config) beside the adjustment's own u and
the flatness error (the report's simulation check); the prediction redone with the run's own
calibrate-stage covariance instead of the expected one (the network part alone against the
adjustment: u and per-axis RMS sigma, predicted / adjusted); the expected plate-dot sigma
against the calibrate stage's residual; and extraction's sigmas per dot size against the sigma
model (information-equivalent: sqrt(mean 1/sigma^2), what a network's precision follows).
Then predicted u against the standard deviation of the errors over the runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import (  # noqa: E402
    CAL_NOISE_PX,
    NOISE_PX,
    calibration,
    chain,
    noisy,
    simulate,
)
from ivmp_core.geometry.camera_model import default_rig  # noqa: E402
from ivmp_core.photogrammetry.adjust_params import AdjustParams  # noqa: E402
from ivmp_core.planning.design_search import poses_of  # noqa: E402
from ivmp_core.planning.network_design import PredictionParams, predict  # noqa: E402
from ivmp_core.planning.observation_sigma import SigmaModel  # noqa: E402
from ivmp_core.planning.path_plan import PlanParams, plan_stations  # noqa: E402
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams  # noqa: E402
from ivmp_core.simulation.scene import SceneParams, build_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--rendered", metavar="STORE", help="score stored rendered demo runs")
    args = ap.parse_args()
    if args.rendered:
        from bench.prediction_rendered import score_store

        score_store(args.rendered)
        return
    scene = build_scene(SceneParams())
    rig = default_rig()
    plan = plan_stations(scene, rig, PlanParams())
    t0 = time.perf_counter()
    sigma = SigmaModel(constant_px=NOISE_PX, major_exponent=0.0)
    pp = PredictionParams(
        sigma=sigma, plate_sigma_px=CAL_NOISE_PX, plate_sigma_factor=1.0, draws=1000
    )
    pred = predict(scene, rig, poses_of(plan.stations), pp, PlateParams(), ViewParams())
    print(f"prediction: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    flat, corr, errs, u_run, sig_run = [], [], {}, [], []
    for seed in range(args.seeds):
        t = simulate(SceneParams(), seed + 1, pose_errors=True)
        rig_s, cov_s = calibration(t.rig, seed + 1)
        s, (rec, r) = chain(t, noisy(t, 200 + seed), rig_s, AdjustParams(), rig_cov=cov_s)
        flat.append(s.flat_err_mm)
        corr.append(s.flat_corr_err_mm)
        u_run.append(s.flat_u_mm)
        sig_run.append(np.sqrt((s.sig**2).mean(0)))
        for tid, e in zip(r.points3d["target_id"].astype(str), s.err, strict=True):
            errs.setdefault(tid, []).append(e)
        print(
            f"seed {seed + 1}: flatness error {s.flat_err_mm * 1000:+.2f} um, "
            f"corrected {s.flat_corr_err_mm * 1000:+.2f} um, adjust's u {s.flat_u_mm * 1000:.2f} um",
            file=sys.stderr,
        )
    spread = np.array([np.std(v, axis=0, ddof=1) for v in errs.values() if len(v) >= 3])
    meas_axis = np.sqrt((spread**2).mean(0))
    pred_axis = np.sqrt((pred.points[["sx_mm", "sy_mm", "sz_mm"]].to_numpy() ** 2).mean(0))
    std_flat, std_corr = float(np.std(flat, ddof=1)), float(np.std(corr, ddof=1))
    print(f"\n{args.seeds} seeds, default scene, default plan, observation level\n")
    print("quantity                               predicted   measured   predicted/measured")
    print(
        f"flatness u vs std of raw error (mm)    {pred.flatness_u_mm:9.4f}  {std_flat:9.4f}"
        f"  {pred.flatness_u_mm / std_flat:8.2f}"
    )
    print(
        f"flatness u vs std of corrected (mm)    {pred.flatness_u_mm:9.4f}  {std_corr:9.4f}"
        f"  {pred.flatness_u_mm / std_corr:8.2f}"
    )
    rms_corr = float(np.sqrt(np.mean(np.square(corr))))
    print(
        f"flatness u vs RMS corrected error (mm) {pred.flatness_u_mm:9.4f}  {rms_corr:9.4f}"
        f"  {pred.flatness_u_mm / rms_corr:8.2f}   <- u's definition: about the truth"
    )
    print(
        f"adjust's own u (mean) vs RMS corr (mm) {np.mean(u_run):9.4f}  {rms_corr:9.4f}"
        f"  {np.mean(u_run) / rms_corr:8.2f}"
    )
    print(
        f"adjust's own u (mean) vs std raw (mm)  {np.mean(u_run):9.4f}  {std_flat:9.4f}"
        f"  {np.mean(u_run) / std_flat:8.2f}"
    )
    for k, axis in enumerate("xyz"):
        print(
            f"RMS sigma {axis} vs per-target spread (mm) {pred_axis[k]:8.4f}  {meas_axis[k]:9.4f}"
            f"  {pred_axis[k] / meas_axis[k]:8.2f}"
        )
    print(
        f"\n(band: 0.8-1.25; a std from {args.seeds} seeds is itself uncertain by "
        f"+-{100 / np.sqrt(2 * (args.seeds - 1)):.0f} %)"
    )


if __name__ == "__main__":
    main()
