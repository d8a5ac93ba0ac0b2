"""`ivmp flatness` as a process against an independent hull + LP reference process.

The reference is the least a separate program needs for the same figure: read x, y, z (pyarrow
for Parquet, numpy for CSV), LSQ plane by SVD, qhull convex hull, then the Chebyshev LP (HiGHS)
on the hull vertices in the LSQ frame, re-solved once in the frame of its own normal (as
`ivmp_core.flatness.minimum_zone.chebyshev_zone` does). Both run as fresh processes; the table
gives wall time and CPU time (user + sys of the child, which a loaded machine inflates less) as
medians, the ratio ivmp / reference on CPU, and where ivmp's process time goes (imports).

Usage: .venv/bin/python bench/cli_flatness.py [--n 1000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]

REFERENCE = r"""
import sys
import numpy as np
path = sys.argv[1]
if path.endswith(".parquet"):
    import pyarrow.parquet as pq
    t = pq.read_table(path, columns=["x", "y", "z"])
    p = np.column_stack([t.column(c).to_numpy() for c in ("x", "y", "z")])
else:
    p = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(0, 1, 2))
from scipy.optimize import linprog
from scipy.spatial import ConvexHull
c = p.mean(axis=0)
basis = np.linalg.svd(p - c, full_matrices=False)[2]
h = (p - c) @ basis.T
v = h[ConvexHull(h / np.ptp(h, axis=0)).vertices]
def zone(v):
    # min t: |z - (a x + b y + d)| <= t / 2, variables (a, b, d, t)
    a = np.column_stack([v[:, 0], v[:, 1], np.ones(len(v))])
    A = np.block([[-a, -0.5 * np.ones((len(v), 1))], [a, -0.5 * np.ones((len(v), 1))]])
    b = np.concatenate([-v[:, 2], v[:, 2]])
    r = linprog([0, 0, 0, 1], A_ub=A, b_ub=b, bounds=[(None, None)] * 3 + [(0, None)],
                method="highs")
    n = np.array([-r.x[0], -r.x[1], 1.0])
    return r.x[3] / np.linalg.norm(n), n / np.linalg.norm(n)
w, n = zone(v)
q = np.linalg.qr(np.column_stack([n, np.eye(3)[:, :2]]))[0]
w, _ = zone(v @ np.column_stack([q[:, 1], q[:, 2], q[:, 0]]))
print(f"{w:.9f}")
"""


def panel_points(n: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 10000, n)
    y = rng.uniform(0, 2500, n)
    z = 0.8 * ((x - 5000) / 5000) ** 2 - 0.4 + 0.3 * np.sin(y / 400) + rng.normal(0, 0.02, n)
    return pd.DataFrame({"x": x, "y": y, "z": z})


def timed(cmd: list[str], repeats: int) -> tuple[float, float, str]:
    """(median wall s, median child CPU s, last stdout) of `cmd` run `repeats` times."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        before = os.times()
        t0 = time.perf_counter()
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        walls.append(time.perf_counter() - t0)
        after = os.times()
        cpus.append(
            after.children_user
            + after.children_system
            - before.children_user
            - before.children_system
        )
        if out.returncode != 0:
            raise SystemExit(f"{cmd}: {out.stderr}")
    assert out is not None
    return statistics.median(walls), statistics.median(cpus), out.stdout


def import_profile(cmd: list[str]) -> list[tuple[str, float]]:
    """Import time (s) per root package (sum of self times, -X importtime) of a process."""
    out = subprocess.run(
        [sys.executable, "-X", "importtime", *cmd[1:]], cwd=ROOT, capture_output=True, text=True
    )
    tops: dict[str, float] = {}
    for line in out.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        own, _, name = line.split("|")
        if not own.split(":")[1].strip().isdigit():  # the header line
            continue
        top = name.strip().split(".")[0]
        tops[top] = tops.get(top, 0.0) + int(own.split(":")[1]) / 1e6
    return sorted(tops.items(), key=lambda kv: -kv[1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cli = [sys.executable, "-m", "flows.cli"]
    ref = [sys.executable, "-c", REFERENCE]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        small = Path(tmp) / "p191.csv"
        panel_points(191, seed=1).to_csv(small, index=False)
        df = panel_points(args.n)
        csv, pq = Path(tmp) / "p.csv", Path(tmp) / "p.parquet"
        df.to_csv(csv, index=False)
        df.to_parquet(pq)
        rows.append(("ivmp --help (start-up only)", timed([*cli, "--help"], args.repeats), None))
        for path in (small, pq, csv):
            ours = timed([*cli, "flatness", str(path), "--method", "exact", "--json"], args.repeats)
            base = timed([*ref, str(path)], args.repeats)
            label = f"{len(pd.read_csv(path)) if path == small else args.n} pts {path.suffix}"
            rows.append((f"ivmp flatness {label} --method exact", ours, base))
            rows.append((f"reference hull + LP {label}", base, None))
        profile = import_profile([*cli, "flatness", str(small), "--method", "exact", "--json"])
    print(f"median of {args.repeats} runs; CPU = user + sys of the child process")
    print(f"{'what':<52} {'wall_s':>8} {'cpu_s':>8} {'cpu / reference':>16}")
    for name, (wall, cpu, _), base in rows:
        ratio = f"{cpu / base[1]:.2f}" if base else "-"
        print(f"{name:<52} {wall:>8.3f} {cpu:>8.3f} {ratio:>16}")
    total = sum(sec for _, sec in profile)
    print(f"imports of `ivmp flatness p191.csv`: {total:.3f} s; by root package (s):")
    print("   " + ", ".join(f"{name} {sec:.3f}" for name, sec in profile[:12]))


if __name__ == "__main__":
    main()
