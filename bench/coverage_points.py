"""Post-processing of a kept `bench/coverage_rendered.py` store: the 3-D points and the plan.

    .venv/bin/python bench/coverage_points.py --store DIR [--json OUT]

For every finished demo run in ``DIR/store`` (the store a `coverage_rendered.py --store DIR`
run keeps) prints, against the simulator's truth (read only by benches and the labelled
simulation check):

1. per run and pooled: the reported sigma / actual RMS error of the 3-D points per axis
   (antenna frame: x along the panel, y across it in its plane, z its normal), after the rigid
   alignment of bench/accuracy.py (as bench/sigma_check.py computes them);
2. per run, the raw minimum zone's error split by what caused it: the z errors' smooth part
   (a quadratic over the panel: bending, which moves the figure one to one and only the
   covariance can cover) and their rough remainder (per-point noise: the noise bias, which the
   bias correction estimates: `flatness_bias_mm` beside it), each alone on the true points;
3. the flatness error (estimate - true) over the runs: its standard deviation against the
   plan's ``predicted_flatness_u_mm`` (the prediction before any image, issue 20) and the
   mean reported u (``flatness_u_mm``), as ratios (1: honest; < 1: understated).

Runs that failed or have no simulation check are skipped and counted. ``--from-stage adjust``
scores the reruns that `coverage_rendered.py --rescore adjust` added instead of the originals.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import rendered_errors  # noqa: E402
from bench.sigma_check import _quadratic_projector  # noqa: E402
from ivmp_core.flatness.minimum_zone import minimum_zone  # noqa: E402
from tasks.storage.stage_files import StoreError  # noqa: E402
from tasks.storage.store import Store  # noqa: E402

AXES = "xyz"


def run_row(store: Store, run_id: str) -> dict[str, object] | None:
    """Per-axis squared errors and sigmas, the flatness error and the u figures of one run."""
    run = store.read_run(run_id)
    try:
        adjust = Path(store.ref_from_run(run, "adjust").dir)
        report = json.loads(
            (Path(store.ref_from_run(run, "report").dir) / "report.json").read_text()
        )
        flat = json.loads(
            (Path(store.ref_from_run(run, "flatness").dir) / "summary.json").read_text()
        )
    except (KeyError, FileNotFoundError, ValueError, StoreError):
        return None
    sim = report.get("simulation_check") or {}
    if sim.get("true_flatness_mm") is None:
        return None
    plan: dict[str, object] = {}
    try:
        plan = json.loads((Path(store.ref_from_run(run, "plan").dir) / "plan.json").read_text())
    except (KeyError, FileNotFoundError, ValueError, StoreError):
        pass
    p3 = pd.read_parquet(adjust / "points3d.parquet")
    err, _, _ = rendered_errors(store, run, p3)
    est = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
    true = est - err
    smooth = _quadratic_projector(pd.DataFrame(true, columns=list(AXES))) @ err[:, 2]
    f_true = minimum_zone(true).flatness_mm
    split = {}
    for name, dz in (("smooth", smooth), ("rough", err[:, 2] - smooth)):
        split[name] = minimum_zone(true + np.c_[0 * dz, 0 * dz, dz]).flatness_mm - f_true
    estimate = flat.get("flatness_estimate_mm", flat.get("flatness_corrected_mm"))
    return {
        "run": run_id,
        "seed": (run.get("config") or {}).get("scene", {}).get("seed"),
        "err2": (err**2).mean(0),
        "sig2": (p3[["sx_mm", "sy_mm", "sz_mm"]].to_numpy() ** 2).mean(0),
        "flat_err_mm": float(estimate) - float(sim["true_flatness_mm"]),
        "u_mm": float(flat["flatness_u_mm"]),
        "predicted_u_mm": plan.get("predicted_flatness_u_mm"),
        "covered": sim.get("ci95_covers_truth"),
        "raw_err_mm": float(flat["flatness_mm"]) - float(sim["true_flatness_mm"]),
        "smooth_z_mm": split["smooth"],
        "rough_z_mm": split["rough"],
        "bias_mm": flat.get("flatness_bias_mm"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True, help="the --store DIR of coverage_rendered.py")
    ap.add_argument("--json", default=None, help="write the per-run rows here")
    ap.add_argument(
        "--from-stage",
        default=None,
        metavar="STAGE",
        help="only the reruns from STAGE (`coverage_rendered.py --rescore adjust`); "
        "default: only the original demo runs",
    )
    args = ap.parse_args()
    root = Path(args.store)
    store = Store(root / "store" if (root / "store").is_dir() else root)
    ids = [i for i in store.list_runs() if store.read_run(i).get("from_stage") == args.from_stage]
    rows = [r for r in (run_row(store, i) for i in ids) if r is not None]
    print(f"{len(rows)} scored runs of {len(ids)} in {root}")
    if not rows:
        return 1
    print(
        "\n| run | seed | RMSE x / y / z mm | sigma / RMSE x / y / z | flatness err mm | u mm |"
        " raw err mm | from smooth z | from rough z | bias estimate |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rmse, ratio = np.sqrt(r["err2"]), np.sqrt(r["sig2"] / r["err2"])  # type: ignore[operator]
        print(
            f"| {r['run']} | {r['seed']} | {' / '.join(f'{v:.4f}' for v in rmse)} |"
            f" {' / '.join(f'{v:.2f}' for v in ratio)} | {r['flat_err_mm']:+.4f} |"
            f" {r['u_mm']:.4f} | {r['raw_err_mm']:+.4f} | {r['smooth_z_mm']:+.4f} |"
            f" {r['rough_z_mm']:+.4f} | {float(r['bias_mm'] or 'nan'):.4f} |"
        )
    err2 = np.mean([r["err2"] for r in rows], axis=0)
    sig2 = np.mean([r["sig2"] for r in rows], axis=0)
    print(
        f"| pooled | {len(rows)} runs | {' / '.join(f'{v:.4f}' for v in np.sqrt(err2))} |"
        f" {' / '.join(f'{v:.2f}' for v in np.sqrt(sig2 / err2))} | | | | | | |"
    )
    fe = np.array([float(r["flat_err_mm"]) for r in rows])  # type: ignore[arg-type]
    u = np.array([float(r["u_mm"]) for r in rows])  # type: ignore[arg-type]
    pred = np.array(
        [float(r["predicted_u_mm"]) for r in rows if r["predicted_u_mm"] is not None]  # type: ignore[arg-type]
    )
    sd = float(fe.std(ddof=1)) if len(fe) > 1 else float("nan")
    rms = float(np.sqrt(np.mean(fe**2)))
    print("\n| flatness error over the runs | mm | ratio to the measured spread |")
    print("|---|---|---|")
    print(f"| sd (estimate - true) | {sd:.4f} | 1 |")
    print(f"| RMS (estimate - true), mean {fe.mean():+.4f} | {rms:.4f} | |")
    print(f"| mean reported u | {u.mean():.4f} | {u.mean() / sd:.2f} |")
    if len(pred):
        print(
            f"| plan's predicted_flatness_u_mm (mean of {len(pred)}) | {pred.mean():.4f} |"
            f" {pred.mean() / sd:.2f} |"
        )
    else:
        print("| plan's predicted_flatness_u_mm | not in these runs' plans | |")
    if args.json:
        out = [
            {**r, "err2": list(map(float, r["err2"])), "sig2": list(map(float, r["sig2"]))}  # type: ignore[call-overload]
            for r in rows
        ]
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
