"""The flatness interval's estimator alone, on the covariance of stored rendered runs.

    .venv/bin/python bench/flatness_estimator.py --store DIR [--runs 3] [--reps 60] [--draws 1000]

Separates the two things a rendered coverage failure can come from: the network's covariance
(is it honest?) and the flatness stage's Monte Carlo estimator (given an honest covariance,
does its bias-corrected interval cover?). For each demo run in DIR (a `coverage_rendered.py
--store`), the simulator's truth targets are moved onto the run's measured frame (the rigid
fit of bench/accuracy.py) and ``--reps`` synthetic measurements are drawn as truth + one draw
of the run's *own* stored covariance, so the covariance is exactly right by construction. Each
goes through the product's `flatness_uncertainty` (non-adaptive, ``--draws`` draws), and per
run the table gives:

* the realised noise bias, mean(F(measured)) - F(true), against the draws' mean excess b_mc:
  their ratio is the bias scale the estimator should have used (the product's is BIAS_SCALE);
* the spread of F(measured) against the draws' standard deviation u_mc (GUM S1's u);
* the coverage of the product's bias-corrected interval (ours) and of GUM S1's plain interval
  of the draws (baseline), and the product's u against the RMS error of its estimate.

Truth is read here only, to build the synthetic measurements and score them. With 60 reps a
true 95 % coverage shows as 0.90-1.00. Measured (issue 20 note): the estimator covers on the
default bow and on waves, and under-covers on the folded twist even with an exact covariance.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import rendered_errors  # noqa: E402
from ivmp_core.flatness.minimum_zone import minimum_zone  # noqa: E402
from ivmp_core.flatness.uncertainty import (  # noqa: E402
    BIAS_SCALE,
    UncertaintyParams,
    flatness_uncertainty,
)
from tasks.storage.covariance_table import read_points_covariance  # noqa: E402
from tasks.storage.stage_files import StoreError  # noqa: E402
from tasks.storage.stage_outputs import surface_points  # noqa: E402
from tasks.storage.store import Store  # noqa: E402


def run_inputs(
    store: Store, run_id: str, centre: str = "truth"
) -> tuple[np.ndarray, object, str] | None:
    """(points the synthetic measurements are drawn about (n, 3): the truth moved onto the
    measured frame, or with ``centre='measured'`` the measured points themselves; their stored
    covariance; scene label)."""
    run = store.read_run(run_id)
    try:
        ref = store.ref_from_run(run, "adjust")
    except (KeyError, StoreError):
        return None
    p3 = surface_points(pd.read_parquet(Path(ref.dir) / "points3d.parquet"))
    err, _, _ = rendered_errors(store, run, p3)
    cov = read_points_covariance(
        ref.dir, lambda schema: store.read_table(ref, schema), p3["target_id"].astype(str).tolist()
    )
    if cov is None:
        return None
    measured = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
    true = measured if centre == "measured" else measured - err
    scene = (run.get("config") or {}).get("scene", {})
    label = f"{scene.get('deformation', {}).get('kind', '?')} seed {scene.get('seed')}"
    return true, cov, label


def score_run(true: np.ndarray, cov: object, reps: int, draws: int) -> dict[str, float]:
    """Synthetic measurements true + one covariance draw, each through the product's estimator."""
    f_true = minimum_zone(true).flatness_mm
    rng = np.random.default_rng(20261225)
    params = UncertaintyParams(draws=draws, adaptive=False)
    rows = []
    factor = None
    if isinstance(cov, np.ndarray):  # a dense covariance (older runs): factored once
        factor = np.linalg.cholesky(cov + 1e-12 * np.eye(len(cov)) * np.trace(cov) / len(cov))
    for rep in range(reps):
        if factor is not None:
            noise = (factor @ rng.standard_normal(len(factor))).reshape(-1, 3)
        else:
            noise = cov.draw(rng, 1)[0]  # type: ignore[attr-defined]
        measured = true + noise
        fig = flatness_uncertainty(
            measured, params.model_copy(update={"seed": rep}), covariance_mm2=cov
        ).get("all", "exact")
        rows.append(
            (fig.value_mm, fig.mc_bias_mm, fig.u_mc_mm, fig.u_mm, fig.corrected_mm)
            + fig.ci95_mm
            + fig.mc_interval_mm
        )
    f1, b_mc, u_mc, u, est, lo, hi, plo, phi = np.array(rows).T
    realised = float(f1.mean() - f_true)
    return {
        "f_true": f_true,
        "realised_bias": realised,
        "realised_bias_se": float(f1.std(ddof=1) / np.sqrt(reps)),
        "b_mc": float(b_mc.mean()),
        "scale": realised / float(b_mc.mean()) if b_mc.mean() > 0 else float("nan"),
        "sd_f": float(f1.std(ddof=1)),
        "u_mc": float(u_mc.mean()),
        "ours": float(np.mean((lo <= f_true) & (f_true <= hi))),
        "gum": float(np.mean((plo <= f_true) & (f_true <= phi))),
        "est_err": float(est.mean() - f_true),
        "u_over_rms": float(u.mean() / np.sqrt(np.mean((est - f_true) ** 2))),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True, help="the --store DIR of coverage_rendered.py")
    ap.add_argument("--runs", type=int, default=3, help="score the first N demo runs")
    ap.add_argument("--reps", type=int, default=60, help="synthetic measurements per run")
    ap.add_argument("--draws", type=int, default=1000, help="Monte Carlo draws per measurement")
    ap.add_argument(
        "--centre",
        choices=("truth", "measured"),
        default="truth",
        help="draw the synthetic measurements about the truth (default) or about the run's "
        "measured points (what a check made without the truth would see)",
    )
    ap.add_argument("--json", default=None, help="write the per-run figures here")
    args = ap.parse_args()
    root = Path(args.store)
    store = Store(root / "store" if (root / "store").is_dir() else root)
    ids = [i for i in store.list_runs() if store.read_run(i).get("from_stage") is None]
    print(
        f"flatness estimator on the runs' own covariance: {args.reps} synthetic measurements "
        f"per run, {args.draws} draws each, about the {args.centre} points, store {root}; "
        f"product bias scale {BIAS_SCALE:.3f}"
    )
    print(
        "\n| run | scene | true mm | realised bias um | b_mc um | implied scale |"
        " SD F / u_mc | coverage ours | GUM S1 plain | ours / GUM | estimate - true um |"
        " u / RMS error |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = []
    for run_id in ids:
        if len(out) >= args.runs:
            break
        inputs = run_inputs(store, run_id, args.centre)
        if inputs is None:
            continue
        t0 = time.perf_counter()
        r = score_run(inputs[0], inputs[1], args.reps, args.draws)
        r.update(run=run_id, scene=inputs[2], seconds=time.perf_counter() - t0)
        out.append(r)
        print(
            f"| {run_id} | {r['scene']} | {r['f_true']:.4f} |"
            f" {1000 * r['realised_bias']:+.1f} +- {1000 * r['realised_bias_se']:.1f} |"
            f" {1000 * r['b_mc']:.1f} | {r['scale']:.2f} | {r['sd_f'] / r['u_mc']:.2f} |"
            f" {r['ours']:.2f} | {r['gum']:.2f} | {r['ours'] / max(r['gum'], 1e-9):.2f} |"
            f" {1000 * r['est_err']:+.1f} | {r['u_over_rms']:.2f} |",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0 if out else 1


if __name__ == "__main__":
    raise SystemExit(main())
