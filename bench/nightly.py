"""Nightly throughput across a Prefect process work pool: runs per minute with 1 and 2 workers.

    .venv/bin/python bench/nightly.py [--runs 30] [--workers 1,2]

Starts its own Prefect server (a temporary IVMP_HOME, a free port), stores `--runs` point-file
runs (`ivmp flatness --store`, 60 points each), then reprocesses the same runs once per
setting: in-process (`pool` unset: today's single-machine nightly, the baseline) and on a
work pool with each worker count of `--workers` (`ivmp nightly worker`, one flow run at once
each). Every setting reruns from `flatness` with its own `flatness.uncertainty.seed`, so no
setting finds another's stage results in the store. Prints one table: wall time of
`ivmp nightly run-now`, runs per minute, and the ratio to the in-process baseline and to one
worker. The server, the nightly and the workers share this machine's cores: on one machine
the pool buys isolation and crash recovery, not speed; separate machines add cores.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "flows.cli"]

_MAKE_RUNS = """
import contextlib, io, json, sys
import numpy as np, pandas as pd
from flows.cli import main
out, ids = sys.argv[1], []
for i in range(int(sys.argv[2])):
    rng = np.random.default_rng(i)
    xy = rng.uniform(0, 1000, size=(60, 2))
    z = np.concatenate([rng.uniform(0.05, 0.45, 54), np.zeros(3), np.full(3, 0.5)])
    path = f"{out}/points{i}.csv"
    pd.DataFrame({"x": xy[:, 0], "y": xy[:, 1], "z": z}).to_csv(path, index=False)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["flatness", path, "--store", "--json"]) == 0
    print(f"stored run {i + 1}/{sys.argv[2]}", file=sys.stderr, flush=True)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config(path: Path, runs: int, seed: int, pool: str | None) -> Path:
    lines = [
        'select = "latest"',
        f"limit = {runs}",
        'from_stage = "flatness"',
        f"set = ['flatness.method=\"lsq\"', 'flatness.uncertainty.seed={seed}']",
    ]
    if pool:
        lines += [f'pool = "{pool}"', "concurrency = 8"]
    path.write_text("\n".join(lines) + "\n")
    return path


def _run_now(env: dict[str, str], cfg: Path) -> tuple[float, int]:
    t0 = time.monotonic()
    out = subprocess.run(
        [*CLI, "nightly", "run-now", "--config", str(cfg), "--json"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=7200,
    )
    wall = time.monotonic() - t0
    if out.returncode != 0:
        sys.exit(f"nightly failed: {out.stderr.strip().splitlines()[-1:]}")
    rows = json.loads(out.stdout.strip().splitlines()[-1])["runs"]
    return wall, sum(r["status"] != "failed" for r in rows)


def _workers(env: dict[str, str], cfg: Path, n: int, logs: Path) -> list[subprocess.Popen[bytes]]:
    procs = []
    for i in range(n):
        procs.append(
            subprocess.Popen(
                [*CLI, "nightly", "worker", "--config", str(cfg), "--name", f"bench-{n}-{i}"],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=(logs / f"worker-{n}-{i}.log").open("w"),
                start_new_session=True,
            )
        )
    return procs


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        os.killpg(p.pid, signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    args = ap.parse_args()
    counts = [int(c) for c in args.workers.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="ivmp-bench-nightly-"))
    env = {
        **os.environ,
        "IVMP_HOME": str(tmp / "home"),
        "IVMP_PREFECT_PORT": str(_free_port()),
        "IVMP_STORE": str(tmp / "store"),
    }
    env.pop("PREFECT_API_URL", None)
    subprocess.run([*CLI, "server", "start", "--no-ui"], cwd=ROOT, env=env, check=True)
    try:
        t0 = time.monotonic()
        subprocess.run(
            [sys.executable, "-c", _MAKE_RUNS, str(tmp), str(args.runs)],
            cwd=ROOT,
            env=env,
            check=True,
        )
        print(f"stored {args.runs} runs in {time.monotonic() - t0:.0f} s", file=sys.stderr)
        results = [
            ("in-process (no pool)", *_run_now(env, _config(tmp / "c0.toml", args.runs, 0, None)))
        ]
        print(f"{results[-1][0]}: {results[-1][1]:.1f} s", file=sys.stderr, flush=True)
        for seed, n in enumerate(counts, start=1):
            cfg = _config(tmp / f"c{seed}.toml", args.runs, seed, "bench-pool")
            subprocess.run(
                [*CLI, "nightly", "deploy", "--config", str(cfg)], cwd=ROOT, env=env, check=True
            )
            procs = _workers(env, cfg, n, tmp)
            try:
                results.append((f"pool, {n} worker(s)", *_run_now(env, cfg)))
                print(f"{results[-1][0]}: {results[-1][1]:.1f} s", file=sys.stderr, flush=True)
            finally:
                _stop(procs)
    finally:
        subprocess.run([*CLI, "server", "stop"], cwd=ROOT, env=env, capture_output=True)
    base = results[0][1] / max(results[0][2], 1)
    one = next((r for r in results if r[0] == "pool, 1 worker(s)"), None)
    print(f"\nnightly reprocessing of {args.runs} point-file runs, cpus {os.cpu_count()}")
    print(
        f"{'setting':<22} {'runs':>5} {'wall s':>8} {'runs/min':>9} {'vs in-process':>14} {'vs 1 worker':>12}"
    )
    for name, wall, done in results:
        rate = 60.0 * done / wall
        vs_one = f"{(one[1] / one[2]) / (wall / done):.2f}" if one and done else "-"
        print(
            f"{name:<22} {done:>5} {wall:>8.1f} {rate:>9.2f} {base / (wall / done):>14.2f} {vs_one:>12}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
