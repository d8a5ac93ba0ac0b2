"""Scale: wall time and peak memory of reconstruct + adjust + uncertainty + flatness per network size.

Observation level (bench/accuracy.py's chain: planned stations with platform positioning errors,
0.014 px centre noise, the true rig; no rendering, no extraction) on the 20 m x 4 m reflector
(configs/scenes/reflector_20m*.toml: 191, 1,000 and 5,000 targets), with the stations the planner
gives. Each size runs in its own process (peak RSS = that process's ru_maxrss), one process per
path:

* ours: the adjustment's covariance factored (`sparse_covariance`: reduced camera system,
  per-point blocks, never a dense 3N x 3N), the flatness Monte Carlo drawing from the factors;
* dense (the baseline, the previous path): `covariance.network_covariance`, the bordered
  (3P + m)^2 inverse, `add_bar_scale_uncertainty` and the Monte Carlo from an eigen-factor of
  the dense 3N x 3N; run only where its predicted memory fits (`--dense-limit-gb`).

Wall seconds depend on what else the machine runs; the CPU seconds (`time.process_time`, all
threads of the process) much less. Columns: seconds per step (the adjustment's own solve and the covariance apart), peak RSS, the
stored covariance (numbers), the RMS over targets of error / sigma per axis against the truth
(scoring only; 1 = honest), and the growth exponent of the total time and memory between sizes
(log ratio over log size ratio). The 5,000-target targets: at most 120 s and 4 GB on 2 cores.

Usage: .venv/bin/python bench/scale.py [--sizes 191,1000,5000] [--draws 1000] [--dense-limit-gb 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENES = {
    191: ROOT / "configs/scenes/reflector_20m_191.toml",
    1000: ROOT / "configs/scenes/reflector_20m_1000.toml",
    5000: ROOT / "configs/scenes/reflector_20m.toml",
}


def _dense_bytes(n_unknowns: int) -> float:
    """The dense path's peak: the bordered matrix, its inverse and the check product."""
    return 3.0 * 8.0 * n_unknowns**2


def one(size: int, path: str, draws: int) -> dict[str, Any]:
    """One size, one path, in this process: the figures of one row."""
    import pandas as pd

    from bench.accuracy import noisy, simulate
    from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
    from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
    from ivmp_core.photogrammetry import adjust_params
    from ivmp_core.photogrammetry import bundle_adjustment as ba
    from ivmp_core.photogrammetry import covariance as dense_cov
    from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
    from ivmp_core.photogrammetry.reconstruction import reconstruct
    from ivmp_core.simulation.scene import SceneParams

    scene = SceneParams.model_validate(tomllib.loads(SCENES[size].read_text()))
    t0 = time.perf_counter()
    truth = simulate(scene, 0, True)
    obs = noisy(truth, 10_000)
    t_sim = time.perf_counter() - t0
    seconds: dict[str, float] = {"covariance": 0.0}
    cpu: dict[str, float] = {"covariance": 0.0}

    def timed(fn: Any) -> Any:
        def wrapper(*a: Any, **k: Any) -> Any:
            s, c = time.perf_counter(), time.process_time()
            out = fn(*a, **k)
            seconds["covariance"] += time.perf_counter() - s
            cpu["covariance"] += time.process_time() - c
            return out

        return wrapper

    def step(name: str, fn: Any, *a: Any, **k: Any) -> Any:
        s, c = time.perf_counter(), time.process_time()
        out = fn(*a, **k)
        seconds[name] = time.perf_counter() - s
        cpu[name] = time.process_time() - c
        return out

    if path == "dense":  # the previous path, patched in where the adjustment calls ours

        def dense_network(net: Any, used: Any, panel: Any, scale_free: bool, cal: Any) -> Any:
            c = dense_cov.network_covariance(net, used, panel, scale_free, cal)
            return _DenseResult(c, net)

        def dense_bars(cov: Any, x: Any, panel: Any, bars: Any) -> Any:
            return _DenseOut(dense_cov.add_bar_scale_uncertainty(cov.dense_all, x, panel, bars))

        ba.sparse_network_covariance = timed(dense_network)  # type: ignore[assignment]
        ba.add_bar_scale_uncertainty_factored = timed(dense_bars)  # type: ignore[assignment]
    else:
        ba.sparse_network_covariance = timed(ba.sparse_network_covariance)  # type: ignore[assignment]
        ba.add_bar_scale_uncertainty_factored = timed(ba.add_bar_scale_uncertainty_factored)  # type: ignore[assignment]

    rec = step("reconstruct", reconstruct, obs, truth.images, truth.rig, ReconstructParams())
    params = adjust_params.AdjustParams()
    args = (obs, truth.images, truth.rig, rec.poses, rec.tracks, rec.points, truth.bars, params)
    r = step("adjust", ba.adjust, *args)
    seconds["adjust"] -= seconds["covariance"]
    cpu["adjust"] -= cpu["covariance"]
    xyz = r.points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()
    step("flatness", evaluate_flatness, xyz, FlatnessParams(method="exact"))
    cov = r.covariance if path == "ours" else r.covariance.matrix  # type: ignore[union-attr]
    mc = UncertaintyParams(draws=draws, seed=0)
    unc = step("monte_carlo", flatness_uncertainty, xyz, mc, covariance_mm2=cov)
    # Scoring only: result labels -> true targets by their tracks' truth (majority).
    truth_of = pd.Series(truth.truth_id[rec.tracks["obs_index"].to_numpy()])
    major = truth_of.groupby(rec.tracks["target_id"].astype(str).to_numpy()).agg(
        lambda v: v.mode().iloc[0]
    )
    ids = major.loc[r.points3d["target_id"].astype(str)].to_numpy()
    true = np.stack([truth.xyz[int(i)] for i in ids])
    from bench.accuracy import _align

    # The truth moved onto the estimate: errors in the antenna frame of sx, sy, sz (moving the
    # estimate onto the truth left them in the world frame, y and z swapped against the sigmas).
    aligned, _ = _align(true, xyz, False)
    err = xyz - aligned
    sig = r.points3d[["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    stored = r.covariance.n_stored if path == "ours" else 3 * len(xyz) * (3 * len(xyz) + 1) // 2  # type: ignore[union-attr]
    return {
        "size": size,
        "path": path,
        "n_points": len(xyz),
        "n_images": int(len(truth.images)),
        "n_observations": int(len(obs)),
        "simulate_s": t_sim,
        **{f"{k}_s": v for k, v in seconds.items()},
        **{f"{k}_cpu_s": v for k, v in cpu.items()},
        "total_s": sum(seconds.values()),
        "total_cpu_s": sum(cpu.values()),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "stored_numbers": int(stored),
        "u_mm": unc.get().u_mm,
        "err_over_sigma": np.sqrt(np.mean((err / sig) ** 2, axis=0)).tolist(),
        "sigma0": r.summary["sigma0"],
    }


class _DenseResult:
    """The dense path's network covariance in the shape the adjustment reads."""

    def __init__(self, c: Any, net: Any) -> None:
        self.sigma0, self.calibration_share = c.sigma0, c.calibration_share
        self.dense_all = c.points_mm2
        self.points = self

    def selected(self, rows: Any) -> _DenseOut:
        r3 = (3 * np.asarray(rows)[:, None] + np.arange(3)).reshape(-1)
        return _DenseOut(self.dense_all[np.ix_(r3, r3)])


class _DenseOut:
    def __init__(self, matrix: np.ndarray) -> None:
        self.matrix = matrix
        self.n_stored = matrix.size

    def selected(self, rows: Any) -> _DenseOut:
        r3 = (3 * np.asarray(rows)[:, None] + np.arange(3)).reshape(-1)
        return _DenseOut(self.matrix[np.ix_(r3, r3)])

    def sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.matrix), 0, None)).reshape(-1, 3)


def _child(size: int, path: str, draws: int) -> dict[str, Any] | None:
    cmd = [sys.executable, __file__, "--one", str(size), "--path", path, "--draws", str(draws)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        print(f"{size} {path}: failed: {out.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="191,1000,5000")
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--dense-limit-gb", type=float, default=3.0)
    ap.add_argument(
        "--rows", nargs="+", metavar="JSON", help="print the tables from saved --one outputs"
    )
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--path", default="ours", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.path, args.draws)))
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    rows: dict[tuple[int, str], dict[str, Any]] = {}
    if args.rows:  # the rows of separate `--one` runs (e.g. run side by side)
        for path in args.rows:
            r = json.loads(Path(path).read_text().strip().splitlines()[-1])
            rows[(r["size"], r["path"])] = r
        sizes = sorted({size for size, _ in rows})
    for size in sizes if not args.rows else []:
        print(f"size {size}: ours ...", file=sys.stderr, flush=True)
        ours = _child(size, "ours", args.draws)
        if ours is None:
            continue
        rows[(size, "ours")] = ours
        need = _dense_need_gb(ours)
        if need > args.dense_limit_gb:
            print(f"size {size}: dense path needs ~{need:.1f} GB: not run", file=sys.stderr)
            continue
        print(f"size {size}: dense ...", file=sys.stderr, flush=True)
        if (dense := _child(size, "dense", args.draws)) is not None:
            rows[(size, "dense")] = dense
    _tables(rows, sizes, args.draws)


def _dense_need_gb(r: dict[str, Any]) -> float:
    """The dense path's predicted peak for a row's network: 3 per point (panel and 4 bar ends)
    plus 6 per station and 6 for the rig offset."""
    return _dense_bytes(3 * (r["n_points"] + 4) + 6 * r["n_images"] // 2 + 6) / 1e9


def _tables(rows: dict[tuple[int, str], dict[str, Any]], sizes: list[int], draws: int) -> None:
    steps = ("reconstruct", "adjust", "covariance", "flatness", "monte_carlo", "total")
    print(f"\n# Scale (observation level, 20 m x 4 m reflector, {draws} Monte Carlo draws)\n")
    print("CPU seconds per step (all threads; wall seconds depend on the machine's load), wall")
    print("seconds of the whole chain, peak RSS, stored covariance numbers, u of the flatness,")
    print("RMS of error / sigma per axis against the truth (1 = honest).\n")
    print(
        "| targets | images | obs | path | reconstruct | adjust | covariance | flatness | MC "
        "| total CPU s | total wall s | peak MB | stored numbers | u mm | err/sigma x, y, z |"
    )
    print("|" + "---|" * 15)
    for (_size, path), r in sorted(rows.items()):
        cells = " | ".join(f"{r[f'{c}_cpu_s']:.2f}" for c in steps)
        es = ", ".join(f"{v:.2f}" for v in r["err_over_sigma"])
        print(
            f"| {r['n_points']} | {r['n_images']} | {r['n_observations']} | {path} | {cells} "
            f"| {r['total_s']:.0f} | {r['peak_mb']:.0f} | {r['stored_numbers']:.3g} "
            f"| {r['u_mm']:.4f} | {es} |"
        )
    print(
        "\n## ours / dense (ratios of CPU seconds, peak RSS, stored numbers; < 1: ours smaller)\n"
    )
    print("| targets | total CPU | covariance CPU | MC CPU | peak memory | stored |")
    print("|---|---|---|---|---|---|")
    for size in sizes:
        o, d = rows.get((size, "ours")), rows.get((size, "dense"))
        if o is None:
            continue
        if d is None:
            need = _dense_need_gb(o)
            print(f"| {o['n_points']} | dense path not run (predicted {need:.1f} GB) | | | | |")
            continue
        print(
            f"| {o['n_points']} | {o['total_cpu_s'] / d['total_cpu_s']:.2f} | "
            f"{o['covariance_cpu_s'] / d['covariance_cpu_s']:.3f} | "
            f"{o['monte_carlo_cpu_s'] / d['monte_carlo_cpu_s']:.2f} | "
            f"{o['peak_mb'] / d['peak_mb']:.2f} | {o['stored_numbers'] / d['stored_numbers']:.4f} |"
        )
    ours = [rows[(s, "ours")] for s in sizes if (s, "ours") in rows]
    print("\n## growth exponents of ours (log ratio / log size ratio; CPU seconds, peak RSS)\n")
    print("| from -> to | total | reconstruct | adjust | covariance | MC | peak memory |")
    print("|---|---|---|---|---|---|---|")
    for a, b in zip(ours, ours[1:], strict=False):
        k = np.log(b["n_points"] / a["n_points"])

        def g(key: str, a: dict[str, Any] = a, b: dict[str, Any] = b, k: float = k) -> str:
            return f"{np.log(b[key] / a[key]) / k:.2f}"

        cells = " | ".join(g(f"{c}_cpu_s") for c in (*steps[-1:], *steps[:3], "monte_carlo"))
        print(f"| {a['n_points']} -> {b['n_points']} | {cells} | {g('peak_mb')} |")


if __name__ == "__main__":
    main()
