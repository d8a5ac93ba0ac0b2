"""Does the plate calibration's covariance cover its actual error? Rendered plates against projected.

For each seed, the demo's plate campaign (16 views of the 13 x 9 dot plate, `ivmp demo`'s
cameras; `--quick`: the quick demo's) is calibrated twice: from rendered, extracted views (what
`ivmp demo` does, as the calibrate stage runs it) and from the dots' projected centres plus
0.02 px of noise (the observation-level campaign, `plate_observations`). Each calibration's
error against the simulator's true rig is set against its own 24 x 24 covariance: chi2 / dof
(1 = honest; above 1 the covariance is understated) and the largest |z| of a parameter. The
truth only scores. Rendered rows give chi2 / dof twice: with the stated centring floor
(`CalibrationParams.centring_floor_px`, the product's covariance) and with the residuals alone
(the baseline, floor 0), and their ratio.

Measured 2026-12-24, residuals alone: rendered full-resolution chi2 / dof 1.44, 1.86, 1.12,
1.61 on seeds 1, 2, 3, 7 (dot residual s = 0.0035-0.0037 px); projected 0.97 over 20 seeds;
quick 1.01, 1.26, 0.84, 0.71, 0.85, 1.43 on seeds 1-6 (s = 0.0072-0.0074 px). The floor was
sized on full seeds 1-3 (pooled 1.47 -> 0.98 with 0.0025 px) and checked on seeds not used to
size it: full 4, 5 pooled 1.29 -> 0.86 (seed 7: 1.61 -> 1.07); quick 1-6 1.02 -> 0.96.

Usage: .venv/bin/python bench/calibration_honesty.py [--seeds 1-3] [--quick] [--projected-only]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.sigma_honesty import seeds_from  # noqa: E402
from ivmp_core.calibration.binocular import RigCalibration, calibrate_rig_from_views  # noqa: E402
from ivmp_core.geometry.camera_model import CAMERAS, Rig  # noqa: E402
from ivmp_core.simulation.calibration_views import campaign_exposure, plate_views  # noqa: E402
from ivmp_core.simulation.plate_observations import calibrate_projected_plates  # noqa: E402


def parameters_of_rig(rig: Rig) -> np.ndarray:
    """(24,) `rig_quality.COVARIANCE_PARAMETERS` of a rig (OpenCV's rotation vector)."""
    v: list[float] = []
    for cam in CAMERAS:
        i = rig.intrinsics(cam)
        v += [i.fx_px, i.fy_px, i.cx_px, i.cy_px, *i.dist]
    a = rig.assistant_from_main
    return np.r_[v, cv2.Rodrigues(a[:3, :3])[0].ravel(), a[:3, 3]]


def parameters_of_calibration(cal: RigCalibration) -> np.ndarray:
    v: list[float] = []
    for c in (cal.main, cal.assistant):
        k = c.camera_matrix
        v += [k[0, 0], k[1, 1], k[0, 2], k[1, 2], *np.ravel(c.dist)]
    return np.r_[v, cv2.Rodrigues(np.asarray(cal.rotation))[0].ravel(), cal.t_mm]


def honesty(cal: RigCalibration, truth: Rig) -> tuple[float, float, int]:
    """(chi2 / dof, largest |z|, dof) of the calibration's error under its covariance."""
    err = parameters_of_calibration(cal) - parameters_of_rig(truth)
    cov = np.asarray(cal.covariance)
    sd = np.sqrt(np.diag(cov))
    k = sd > 0
    chi2 = float(err[k] @ np.linalg.solve(cov[np.ix_(k, k)], err[k]))
    return chi2 / k.sum(), float(np.max(np.abs(err[k] / sd[k]))), int(k.sum())


def rendered_calibration(seed: int, quick: bool = False) -> tuple[RigCalibration, Rig]:
    """The calibrate stage's simulated campaign of `ivmp demo [--quick] --seed SEED`, in-process."""
    from flows.demo_config import demo_config
    from tasks.stages import calibrate
    from tasks.stages.calibrate import plate_view_boards

    args = argparse.Namespace(scene=None, seed=seed, quick=quick, set=[], target_u_mm=None)
    cfg = demo_config(args)
    sp = calibrate.stage_params(cfg.calibrate, cfg.rig, cfg.acquire.render, seed, True)
    campaign = sp.campaign
    assert campaign is not None
    views = plate_views(campaign.cameras, campaign.plate, campaign.views)
    render = campaign_exposure(
        campaign.cameras, campaign.plate, views, campaign.render, campaign.views.max_dot_fill
    )
    campaign = campaign.model_copy(update={"render": render})
    found = []
    for k, view in enumerate(views):
        found.append(plate_view_boards(k, view, campaign))
        print(f"seed {seed}: plate view {k + 1}/{len(views)}", file=sys.stderr, flush=True)
    sizes = [
        (campaign.cameras.intrinsics(c).width_px, campaign.cameras.intrinsics(c).height_px)
        for c in CAMERAS
    ]
    cal = calibrate_rig_from_views(
        [m for m, _ in found],
        [a for _, a in found],
        campaign.plate.board(),
        sizes[0],
        sizes[1],
        [f"view{k:02d}" for k in range(len(views))],
        sp.calibration,
    )
    return cal, cfg.rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-3", help="inclusive range")
    ap.add_argument("--projected-only", action="store_true", help="skip the rendered plates")
    ap.add_argument("--quick", action="store_true", help="the quick demo's cameras and images")
    args = ap.parse_args()
    print(
        "| seed | plates | chi2 / dof (ours, floor) | chi2 / dof (residuals alone) | ratio | "
        "max abs z | dof | dot residual px | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    pooled: dict[str, list[tuple[float, int]]] = {"projected": [], "rendered": []}
    for seed in seeds_from(args.seeds):
        cases = ["projected"] if args.projected_only else ["projected", "rendered"]
        for case in cases:
            t0 = time.perf_counter()
            if case == "rendered":
                cal, truth = rendered_calibration(seed, args.quick)
            else:
                from ivmp_core.geometry.camera_model import default_rig
                from ivmp_core.simulation.calibration_views import PlateParams, ViewParams

                truth = default_rig()
                cal, _ = calibrate_projected_plates(
                    truth, PlateParams(), ViewParams(seed=seed), seed
                )
            ratio, zmax, dof = honesty(cal, truth)
            s2 = cal.residual_sigma_px**2
            bare = ratio * (s2 + cal.centring_floor_px**2) / s2  # the covariance scales exactly
            pooled[case].append((ratio, dof))
            print(
                f"| {seed} | {case} | {ratio:.2f} | {bare:.2f} | {ratio / bare:.2f} | {zmax:.2f} | "
                f"{dof} | {cal.residual_sigma_px:.4f} | {time.perf_counter() - t0:.0f} |",
                flush=True,
            )
    for case, rows in pooled.items():
        if rows:
            dof = sum(d for _, d in rows)
            print(
                f"\n{case}: pooled chi2 / dof {sum(r * d for r, d in rows) / dof:.2f} ({dof} dof)"
            )


if __name__ == "__main__":
    main()
