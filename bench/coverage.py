"""Coverage of the flatness uncertainty: does the 95 % interval contain the true flatness 95 %
of the time?

Each repetition simulates one measurement of a known panel (the simulator's truth targets),
runs the Monte Carlo uncertainty on the measured points exactly as the flatness stage does,
and checks whether the interval contains the true minimum zone. Two intervals are scored:

* ours: the bias-corrected interval, `flatness_ci95_mm` (see ivmp_core/flatness/uncertainty.py);
* baseline: GUM S1's plain probabilistically symmetric interval of the draws
  (`flatness_mc_interval_mm`), which ignores the minimum zone's noise bias.

Modes:

* `--mode covariance` (default): the measured points are the truth plus a draw from a known
  covariance with the structure a bundle adjustment produces: independent per-point errors
  (sigma_x, sigma_depth, sigma_z), a common rigid-body motion (datum; must not matter) and a
  correlated low-order bending of the depth coordinate (must matter).
* `--mode adjust`: observation-level simulation (`simulate_observations`: truth projected into
  the planned images + 0.014 px of centre noise, the size extraction achieves), reconstruction
  and bundle adjustment (bench/accuracy.py's chain and 6 m x 2 m panel, 130 targets), whose
  covariance is then used; F_true is that of the true targets the adjustment returned.

Regimes (scene deformation): signal-dominated shapes (bow, waves: the extremes are a few points
well apart from the rest) and a nearly flat panel where noise dominates the shape (many points
compete for the extremes: the noise bias is largest and hardest to correct).

Usage: .venv/bin/python bench/coverage.py [--reps 100] [--draws 1000] [--mode covariance|adjust]
       [--regimes bow,waves,flat,twist,random]
(--draws defaults to the product's 1000.)
With 100 repetitions a true 95 % coverage shows as 90-99 % (binomial 2-sigma band).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ivmp_core.flatness.minimum_zone import minimum_zone  # noqa: E402
from ivmp_core.flatness.uncertainty import (  # noqa: E402
    U_BIAS_FRACTION,
    FigureUncertainty,
    UncertaintyParams,
    flatness_uncertainty,
)
from ivmp_core.simulation.deformation import DeformationParams  # noqa: E402
from ivmp_core.simulation.scene import SceneParams, build_scene  # noqa: E402

# Per-point 1-sigma (mm): x along the panel, y = depth (the camera's viewing axis), z across.
SIGMA_MM = (0.008, 0.020, 0.008)
DATUM_SHIFT_MM = 0.05
DATUM_ROT_RAD = 1e-5
BENDING_MM = 0.005  # 1-sigma of a quadratic depth bending over the panel length

REGIMES = (
    ("bow 0.5 mm", DeformationParams(kind="bow", amplitude_mm=0.5)),
    ("waves 0.2 mm", DeformationParams(kind="waves", amplitude_mm=0.2)),
    ("flat 0.02 mm (noise-dominated)", DeformationParams(kind="bow", amplitude_mm=0.02)),
    # Separated extremes (a few corner or peak targets decide the zone; issue 20's folded and
    # held-out scenes showed the bias correction over-correcting there).
    ("twist 0.8 mm", DeformationParams(kind="twist", amplitude_mm=0.8)),
    ("random 0.6 mm", DeformationParams(kind="random", amplitude_mm=0.6)),
)


def structured_covariance(points: np.ndarray) -> np.ndarray:
    """(3n, 3n) covariance: independent + rigid datum motion + quadratic depth bending."""
    n = len(points)
    c = points - points.mean(axis=0)
    cov = np.diag(np.tile(np.square(SIGMA_MM), n))
    rigid = np.zeros((3 * n, 6))
    for i, p in enumerate(c):
        rigid[3 * i : 3 * i + 3, :3] = np.eye(3)
        rigid[3 * i : 3 * i + 3, 3:] = -np.array(
            [[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]]
        )
    sd = np.array([DATUM_SHIFT_MM] * 3 + [DATUM_ROT_RAD] * 3)
    cov += rigid @ np.diag(sd**2) @ rigid.T
    u = c[:, 0] / np.abs(c[:, 0]).max()
    bend = np.zeros(3 * n)
    bend[1::3] = u**2 - np.mean(u**2)
    cov += BENDING_MM**2 * np.outer(bend, bend)
    return cov


@dataclass
class Row:
    regime: str
    true_mm: float
    actual_bias_mm: float
    estimated_bias_mm: float
    actual_sd_mm: float
    mean_u_mm: float
    ours_pct: float
    baseline_pct: float
    ours_width_mm: float
    alt_pct: float
    bias_rsd: float
    seconds: float


class CovarianceMeasurement:
    """The truth plus a draw from a known structured covariance (mode `covariance`)."""

    def __init__(self, defo: DeformationParams, seed: int) -> None:
        scene = build_scene(SceneParams(deformation=defo))
        self.truth = scene.truth_targets()[["x_mm", "y_mm", "z_mm"]].to_numpy()
        self.true_mm = minimum_zone(self.truth).flatness_mm
        self.cov = structured_covariance(self.truth)
        self.factor = np.linalg.cholesky(self.cov + 1e-15 * np.eye(len(self.cov)))
        self.rng = np.random.default_rng(seed)

    def measure(self, rep: int) -> tuple[np.ndarray, np.ndarray, float]:
        delta = self.factor @ self.rng.standard_normal(len(self.cov))
        return self.truth + delta.reshape(-1, 3), self.cov, self.true_mm


class AdjustedMeasurement:
    """Observation-level simulation + reconstruction + bundle adjustment (mode `adjust`):
    bench/accuracy.py's chain (planned stations with platform positioning errors, 0.014 px
    centre noise, calibrated rig, scale bars); the covariance is the adjustment's own."""

    def __init__(self, defo: DeformationParams, seed: int) -> None:
        from bench.accuracy import SECOND, simulate

        self.truth = simulate(SECOND.model_copy(update={"deformation": defo}), seed, True)

    def measure(self, rep: int) -> tuple[np.ndarray, Any, float]:
        import pandas as pd

        from bench.accuracy import noisy
        from ivmp_core.photogrammetry.adjust_params import AdjustParams
        from ivmp_core.photogrammetry.bundle_adjustment import adjust
        from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
        from ivmp_core.photogrammetry.reconstruction import reconstruct

        t = self.truth
        obs = noisy(t, 10_000 + rep)
        rec = reconstruct(obs, t.images, t.rig, ReconstructParams())
        r = adjust(obs, t.images, t.rig, rec.poses, rec.tracks, rec.points, t.bars, AdjustParams())
        # Result labels -> true targets by their tracks' truth (majority), to score only.
        truth_of = pd.Series(t.truth_id[rec.tracks["obs_index"].to_numpy()])
        major = truth_of.groupby(rec.tracks["target_id"].astype(str).to_numpy()).agg(
            lambda v: v.mode().iloc[0]
        )
        ids = major.loc[r.points3d["target_id"].astype(str)].to_numpy()
        true = np.stack([t.xyz[int(i)] for i in ids])
        measured = r.points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()
        # The factored covariance, drawn from as the flatness stage does (no dense 3N x 3N).
        return measured, r.covariance, float(minimum_zone(true).flatness_mm)


# The previous rule, scored beside ours: u_bias = ALT_U_BIAS_FRACTION x bias (ours: 0.3 bias,
# U_BIAS_FRACTION in ivmp_core/flatness/uncertainty.py, where both are explained).
ALT_U_BIAS_FRACTION = 0.4


def _covered_with(unc: FigureUncertainty, f_true: float, fraction: float) -> bool:
    lo, hi = unc.mc_interval_mm
    u_b = fraction * unc.bias_mm
    corrected = unc.value_mm - unc.bias_mm
    below = float(np.hypot(hi - unc.mc_mean_mm, 1.96 * u_b))
    above = float(np.hypot(unc.mc_mean_mm - lo, 1.96 * u_b))
    return max(0.0, corrected - below) <= f_true <= corrected + above


def run_regime(
    name: str, defo: DeformationParams, reps: int, draws: int, mode: str, seed: int
) -> Row:
    source = (CovarianceMeasurement if mode == "covariance" else AdjustedMeasurement)(defo, seed)
    est, bias, u, ours, base, width, truths, alt = [], [], [], [], [], [], [], []
    t0 = time.perf_counter()
    for r in range(reps):
        measured, used_cov, f_true = source.measure(r)
        unc = flatness_uncertainty(
            measured, UncertaintyParams(draws=draws, seed=r), covariance_mm2=used_cov
        ).get()
        truths.append(f_true)
        est.append(unc.value_mm - f_true)
        bias.append(unc.bias_mm)
        u.append(unc.u_mm)
        ours.append(unc.ci95_mm[0] <= f_true <= unc.ci95_mm[1])
        alt.append(_covered_with(unc, f_true, ALT_U_BIAS_FRACTION))
        base.append(unc.mc_interval_mm[0] <= f_true <= unc.mc_interval_mm[1])
        width.append(unc.ci95_mm[1] - unc.ci95_mm[0])
        if (r + 1) % 10 == 0 or mode == "adjust":
            print(f"  {name}: {r + 1}/{reps}", file=sys.stderr, flush=True)
    return Row(
        regime=name,
        true_mm=float(np.mean(truths)),
        actual_bias_mm=float(np.mean(est)),
        estimated_bias_mm=float(np.mean(bias)),
        actual_sd_mm=float(np.std(est, ddof=1)),
        mean_u_mm=float(np.mean(u)),
        ours_pct=100.0 * float(np.mean(ours)),
        baseline_pct=100.0 * float(np.mean(base)),
        ours_width_mm=float(np.mean(width)),
        alt_pct=100.0 * float(np.mean(alt)),
        bias_rsd=float(np.std(bias, ddof=1) / max(np.mean(bias), 1e-300)),
        seconds=time.perf_counter() - t0,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("--draws", type=int, default=UncertaintyParams().draws)
    ap.add_argument("--mode", choices=("covariance", "adjust"), default="covariance")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--regimes", default="", help="comma-separated substrings of regime names")
    args = ap.parse_args()
    print(
        f"coverage of the 95 % flatness interval: {args.reps} repetitions x {args.draws} draws,"
        f" mode {args.mode}; "
        + (
            f"sigmas x/depth/z {SIGMA_MM} mm + datum motion + bending {BENDING_MM} mm;"
            " 191 targets, 10 m x 2.5 m panel"
            if args.mode == "covariance"
            else "reconstruct + adjust of 0.014 px observations; 130 targets, 6 m x 2 m panel"
        )
    )
    head = (
        f"{'regime':<32} {'F_true':>8} {'bias':>8} {'bias_est':>8} {'sd':>8} {'u':>8}"
        f" {'ours %':>7} {'GUM-S1 %':>8} {'ours/base':>9} {'width':>8} {'alt %':>6}"
        f" {'est rsd':>7} {'s':>6}"
    )
    print(head)
    print("-" * len(head), flush=True)
    for name, defo in REGIMES:  # each row printed as soon as its regime is done
        if args.regimes and not any(k in name for k in args.regimes.split(",")):
            continue
        r = run_regime(name, defo, args.reps, args.draws, args.mode, args.seed)
        ratio = r.ours_pct / r.baseline_pct if r.baseline_pct else float("inf")
        print(
            f"{r.regime:<32} {r.true_mm:8.4f} {r.actual_bias_mm:+8.4f} {r.estimated_bias_mm:+8.4f}"
            f" {r.actual_sd_mm:8.4f} {r.mean_u_mm:8.4f} {r.ours_pct:7.1f} {r.baseline_pct:8.1f}"
            f" {ratio:9.2f} {r.ours_width_mm:8.4f} {r.alt_pct:6.1f} {r.bias_rsd:7.2f}"
            f" {r.seconds:6.0f}",
            flush=True,
        )
    print(
        "bias = mean(F_measured) - F_true (actual); bias_est = mean of the Monte Carlo estimate;"
        " sd = spread of F_measured; u = mean reported standard uncertainty; ours = bias-"
        "corrected interval, GUM-S1 = plain interval of the draws (baseline); alt = ours with"
        " the previous u_bias = 0.4 bias; est rsd = relative spread of"
        f" the bias estimate over the repetitions (ours takes u_bias = {U_BIAS_FRACTION} bias); mm"
    )


if __name__ == "__main__":
    main()
