"""Low-order network modes of stored rendered runs: realised error against the covariance's.

    .venv/bin/python bench/network_modes.py --store DIR [--store DIR2 ...] [--mode self|campaign]

Per-point sigma / RMSE ratios pool every point and so hide a wrong *correlation*: a network
whose points are individually honest can still stretch or bend as a whole more than its
covariance says, and the flatness (bend, twist) and lengths (stretch) move one to one with
such modes. For every demo run in each DIR (a `coverage_rendered.py --store`), the errors
against the simulator's truth (after the rigid fit of bench/accuracy.py, antenna frame) are
fitted with one low-order mode at a time, with the lower-order terms beside it:

* x-stretch, y-stretch: dx ~ x, dy ~ y (a scale error along / across the panel);
* z-twist, z-bow-x, z-bow-y: dz ~ x y, x^2, y^2 (with 1, x, y);

and the same linear estimator applied to the run's own stored covariance gives the mode's
predicted standard deviation. z = realised / predicted; over honest runs RMS z is ~1 (with n
runs, 0.6-1.4 at n = 8). Truth is read here only, to score.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.accuracy import rendered_errors  # noqa: E402
from tasks.storage.covariance_table import read_points_covariance  # noqa: E402
from tasks.storage.stage_files import StoreError  # noqa: E402
from tasks.storage.store import Store  # noqa: E402

# mode name -> (error axis, basis columns as functions of normalised x, y; the mode's column)
MODES = {
    "x-stretch": (0, ("1", "y", "x"), 2),
    "y-stretch": (1, ("1", "x", "y"), 2),
    "z-twist": (2, ("1", "x", "y", "xy"), 3),
    "z-bow-x": (2, ("1", "x", "y", "xx"), 3),
    "z-bow-y": (2, ("1", "x", "y", "yy"), 3),
}


def _column(name: str, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return {"1": np.ones_like(x), "x": x, "y": y, "xy": x * y, "xx": x * x, "yy": y * y}[name]


def run_modes(store: Store, run_id: str) -> dict[str, tuple[float, float]] | None:
    """mode -> (realised coefficient, predicted sd), mm at the panel's edge; None if unscored."""
    run = store.read_run(run_id)
    try:
        ref = store.ref_from_run(run, "adjust")
    except (KeyError, StoreError):
        return None
    p3 = pd.read_parquet(Path(ref.dir) / "points3d.parquet")
    ids = p3["target_id"].astype(str).tolist()
    cov = read_points_covariance(ref.dir, lambda schema: store.read_table(ref, schema), ids)
    if cov is None:
        return None
    c = cov if isinstance(cov, np.ndarray) else cov.dense()
    err, _, _ = rendered_errors(store, run, p3)
    xyz = p3[["x_mm", "y_mm", "z_mm"]].to_numpy()
    span = np.ptp(xyz[:, :2], axis=0) / 2.0
    x, y = ((xyz[:, :2] - xyz[:, :2].mean(0)) / span).T
    out = {}
    for mode, (axis, names, k) in MODES.items():
        basis = np.column_stack([_column(n, x, y) for n in names])
        w = np.linalg.pinv(basis)[k]
        full = np.zeros(3 * len(ids))
        full[axis::3] = w
        out[mode] = (float(w @ err[:, axis]), float(np.sqrt(full @ c @ full)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", action="append", required=True, help="coverage_rendered store")
    ap.add_argument("--mode", default=None, help="only runs of this calibrate.mode")
    args = ap.parse_args()
    z: dict[str, list[float]] = {m: [] for m in MODES}
    print("| run | calibrate | " + " | ".join(f"{m} um (z)" for m in MODES) + " |")
    print("|---|---|" + "---|" * len(MODES))
    for root in args.store:
        path = Path(root)
        store = Store(path / "store" if (path / "store").is_dir() else path)
        for run_id in store.list_runs():
            run = store.read_run(run_id)
            mode = ((run.get("config") or {}).get("calibrate") or {}).get("mode")
            if args.mode and mode != args.mode:
                continue
            modes = run_modes(store, run_id)
            if modes is None:
                continue
            cells = []
            for m, (value, sd) in modes.items():
                z[m].append(value / sd)
                cells.append(f"{1000 * value:+.1f} / {1000 * sd:.1f} ({value / sd:+.2f})")
            print(f"| {run_id} | {mode} | " + " | ".join(cells) + " |", flush=True)
    n = len(next(iter(z.values())))
    if not n:
        print("no scored runs")
        return 1
    print(
        f"| RMS z over {n} runs (1: honest) | | "
        + " | ".join(f"{np.sqrt(np.mean(np.square(v))):.2f}" for v in z.values())
        + " |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
