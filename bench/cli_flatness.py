"""`ivmp flatness` as a process: total time on 1e6 points, and what start-up and file reading cost.

Baseline for the ratio: the same computation in-process (read + evaluate_flatness), so the table
shows the process overhead. Usage: .venv/bin/python bench/cli_flatness.py [--n 1000000]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def panel_points(n: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 10000, n)
    y = rng.uniform(0, 2500, n)
    z = 0.8 * ((x - 5000) / 5000) ** 2 - 0.4 + 0.3 * np.sin(y / 400) + rng.normal(0, 0.02, n)
    return pd.DataFrame({"x": x, "y": y, "z": z})


def timed(cmd: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        times.append(time.perf_counter() - t0)
        if out.returncode != 0:
            raise SystemExit(f"{cmd}: {out.stderr}")
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cli = [sys.executable, "-m", "flows.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        df = panel_points(args.n)
        csv, pq = Path(tmp) / "p.csv", Path(tmp) / "p.parquet"
        df.to_csv(csv, index=False)
        df.to_parquet(pq)
        rows = [("ivmp --help (start-up only)", timed([*cli, "--help"], args.repeats))]
        rows.append(
            (
                "import flows.cli + core + pandas",
                timed(
                    [
                        sys.executable,
                        "-c",
                        "import flows.cli, ivmp_core.flatness.evaluation, tasks.point_files",
                    ],
                    args.repeats,
                ),
            )
        )
        for path in (pq, csv):
            rows.append(
                (
                    f"ivmp flatness {path.suffix} --method exact",
                    timed(
                        [*cli, "flatness", str(path), "--method", "exact", "--json"], args.repeats
                    ),
                )
            )
        rows.append(
            (
                "ivmp flatness .parquet --method all",
                timed([*cli, "flatness", str(pq), "--method", "all", "--json"], args.repeats),
            )
        )
        from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
        from tasks.point_files import read_points_file

        t0 = time.perf_counter()
        pts = read_points_file(pq)
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        evaluate_flatness(pts[["x_mm", "y_mm", "z_mm"]].to_numpy(), FlatnessParams(method="exact"))
        t_eval = time.perf_counter() - t0
    base = t_read + t_eval
    print(
        f"n = {args.n} points; median of {args.repeats} runs; baseline = in-process read + exact "
        f"({t_read:.3f} s read .parquet + {t_eval:.3f} s exact)"
    )
    print(f"{'what':<40} {'seconds':>9} {'x baseline':>11}")
    for name, sec in rows:
        print(f"{name:<40} {sec:>9.3f} {sec / base:>11.2f}")


if __name__ == "__main__":
    main()
