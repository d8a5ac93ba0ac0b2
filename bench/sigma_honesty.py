"""Are the adjustment's per-point sigmas honest? Observation level, per axis, over seeds (issue 20).

Each seed runs bench/accuracy.py's chain on a scene: the planned stations perturbed by platform
positioning errors (2 mm, 0.05 deg per axis), every visible target's image centroid plus
0.014 px of centre noise (`simulate_observations`, no rendering, no extraction), a plate
calibration from projected dots (16 views, 0.02 px) with its 24 x 24 covariance, then
`reconstruct` and the rig-constrained `adjust`. Truth only scores the result.

Scoring (ours): the truth moved onto the estimate by a rigid least-squares fit over the scored
panel targets, so the errors are in the estimate's antenna frame (x along the panel, y across it
in its plane, z its normal), the frame of the reported sx, sy, sz. The covariance's datum is
the inner constraint on the panel points, i.e. the same rigid fit; the bench checks it by
S-transforming the dense covariance onto the datum of the scored targets (`datum check`: the
largest relative change of a sigma, 0 when the datums agree).

Baseline (bench/scale.py's former scoring, the source of the "y understated 1.47x" on the
reflector): the estimate moved onto the truth, so the errors are in the simulator's WORLD frame
(x along, y the panel's normal, z up = across the panel), divided by the antenna-frame sigmas:
its "y" is the normal error over the in-plane sigma, its "z" the in-plane error over the normal
sigma.

Error sources (`--sources`): each run again with one source switched off, bench-only:
``positioning`` (stations at their planned poses), ``calibration`` (the simulator's true rig,
no calibration covariance), ``eccentricity`` (observations at the image of each 3D centre, the
adjustment's eccentricity correction off). Image noise stays on (it sets sigma0).

Ratios are RMS sigma / RMS error per axis, pooled over the seeds (1 = honest, band 0.8-1.25;
below 0.8 the sigmas are understated). A single seed's x ratio is not informative: the x errors
of one run are dominated by a few low-order modes (scale, bending), so per run it scatters
0.6-2.4 while the pooled ratio is 1.1.

Usage: .venv/bin/python bench/sigma_honesty.py [--scenes default,waves_6m,folded_panels,held_out_8m]
       [--seeds 101-110] [--sources]
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import _align, calibration, noisy, simulate  # noqa: E402
from ivmp_core.photogrammetry.adjust_params import AdjustParams  # noqa: E402
from ivmp_core.photogrammetry.bundle_adjustment import adjust  # noqa: E402
from ivmp_core.photogrammetry.covariance import datum_basis  # noqa: E402
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams  # noqa: E402
from ivmp_core.photogrammetry.reconstruction import reconstruct  # noqa: E402
from ivmp_core.simulation.scene import SceneParams  # noqa: E402

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"
SOURCES = ("positioning", "calibration", "eccentricity")


@dataclass
class Scored:
    err: np.ndarray  # (N, 3) antenna frame, mm
    err_world: np.ndarray  # (N, 3) the baseline's world-frame errors, mm
    sig: np.ndarray  # (N, 3) reported sx, sy, sz, mm
    datum_change: float  # largest relative sigma change under the S-transformation
    sigma0: float


def s_transformed_sigmas(cov_mm2: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(N, 3) sigmas of ``cov_mm2`` (3N, 3N) S-transformed onto the inner (rigid, 6-parameter)
    datum of the points ``xyz`` (N, 3): P C P^T with P the projector off their rigid motions."""
    g, _ = np.linalg.qr(datum_basis(xyz, scale=False))
    p = np.eye(len(g)) - g @ g.T
    return np.sqrt(np.clip(np.diag(p @ cov_mm2 @ p.T), 0.0, None)).reshape(-1, 3)


def run_seed(scene: SceneParams, seed: int, off: str | None) -> Scored:
    """One observation-level run of ``scene``, with error source ``off`` switched off."""
    centres = "projected" if off == "eccentricity" else "image"
    truth = simulate(scene, seed, pose_errors=off != "positioning", centres=centres)
    if off == "calibration":
        rig, rig_cov = truth.rig, None
    else:
        rig, rig_cov = calibration(truth.rig, seed)
    obs = noisy(truth, 200 + seed)
    params = AdjustParams(eccentricity_passes=0 if off == "eccentricity" else 2)
    rec = reconstruct(obs, truth.images, rig, ReconstructParams())
    r = adjust(
        obs, truth.images, rig, rec.poses, rec.tracks, rec.points, truth.bars, params, rig_cov
    )
    # Result labels -> true targets by the majority truth of their tracks (scoring only).
    truth_of = pd.Series(truth.truth_id[rec.tracks["obs_index"].to_numpy()])
    major = truth_of.groupby(rec.tracks["target_id"].astype(str).to_numpy()).agg(
        lambda v: v.mode().iloc[0]
    )
    ids = major.loc[r.points3d["target_id"].astype(str)].to_numpy()
    true = np.stack([truth.xyz[int(i)] for i in ids])
    est = r.points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()
    sig = r.points3d[["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    moved_truth, _ = _align(true, est, scale=False)
    moved_est, _ = _align(est, true, scale=False)
    s_sig = s_transformed_sigmas(r.covariance_mm2, est)
    return Scored(
        est - moved_truth,
        moved_est - true,
        sig,
        float(np.max(np.abs(s_sig / sig - 1.0))),
        float(r.summary["sigma0"]),
    )


def scene_params(name: str) -> SceneParams:
    path = Path(name) if name.endswith(".toml") else SCENES / f"{name}.toml"
    return SceneParams.model_validate(tomllib.loads(path.read_text()))


def pooled(runs: list[Scored]) -> dict[str, np.ndarray | float]:
    err = np.concatenate([r.err for r in runs])
    world = np.concatenate([r.err_world for r in runs])
    sig = np.concatenate([r.sig for r in runs])
    rms = lambda a: np.sqrt((a**2).mean(0))  # noqa: E731
    per_run = np.array([rms(r.sig) / rms(r.err) for r in runs])
    return {
        "rmse": rms(err),
        "rmse_world": rms(world),
        "sigma": rms(sig),
        "per_run_min": per_run.min(0),
        "per_run_max": per_run.max(0),
        "datum": max(r.datum_change for r in runs),
        "sigma0": float(np.mean([r.sigma0 for r in runs])),
    }


def seeds_from(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="default,waves_6m,folded_panels,held_out_8m")
    ap.add_argument("--seeds", default="101-110", help="inclusive range, e.g. 101-110")
    ap.add_argument("--sources", action="store_true", help="also each error source off in turn")
    args = ap.parse_args()
    seeds = seeds_from(args.seeds)
    cases: list[str | None] = [None, *SOURCES] if args.sources else [None]
    print(
        f"observation level, seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}); ratio = RMS sigma / "
        "RMS error, pooled over seeds (band 0.8-1.25)\n"
    )
    print(
        "| scene | off | axis | RMS error um | RMS sigma um | ratio (ours, antenna frame) "
        "| per-seed range | baseline RMS error um | baseline ratio (world-frame errors) "
        "| datum check | sigma0 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.scenes.split(","):
        scene = scene_params(name)
        for off in cases:
            t0 = time.perf_counter()
            runs = []
            for seed in seeds:
                runs.append(run_seed(scene, seed, off))
                print(f"{name} off={off} seed {seed} done", file=sys.stderr, flush=True)
            p = pooled(runs)
            for k, axis in enumerate("xyz"):
                rmse, sig, world = (
                    1e3 * float(p[key][k])  # type: ignore[index]
                    for key in ("rmse", "sigma", "rmse_world")
                )
                lo, hi = (float(p[key][k]) for key in ("per_run_min", "per_run_max"))  # type: ignore[index]
                print(
                    f"| {Path(name).stem} | {off or '-'} | {axis} | {rmse:.2f} | {sig:.2f} | "
                    f"{sig / rmse:.2f} | {lo:.2f}-{hi:.2f} | {world:.2f} | {sig / world:.2f} | "
                    f"{p['datum']:.1e} | {p['sigma0']:.3f} |",
                    flush=True,
                )
            print(f"{name} off={off}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
