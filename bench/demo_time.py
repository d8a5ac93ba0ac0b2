"""`ivmp demo --quick` wall time from a cold start, with the compute pool and without it.

    .venv/bin/python bench/demo_time.py [--reps N] [--full] [--database existing|new]

Each repetition runs the demo from a stopped Prefect server, in a new IVMP home and store, the
wall clock from the command's start to its exit. `--database existing` (default): the home's
server was started and stopped once before, so its SQLite database exists (every run but a
machine's first); `new`: the first run on a fresh machine, whose server start also creates the
database (Prefect's migrations, ~10 s more). Baseline: ``IVMP_WORKERS=1``, i.e. everything in the
CLI's one process as before the compute pool (`tasks/parallel/compute_pool.py`) and the early start of
the calibration (`flows/pipeline_flow.py: run_concurrently`); the early server start applies to both.
Prints the wall times, the time to the flow run's start (the server start), the stage times
of the last repetition and the ratios baseline / ours. The flatness must be the same number
in every run (same seed, same keys): the pool changes where the work runs, never its result.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IVMP = ROOT / ".venv" / "bin" / "ivmp"


def _one(env_extra: dict[str, str], full: bool, database: str) -> dict:
    home = Path(tempfile.mkdtemp(prefix="ivmp-home-"))
    store = home / "store"
    env = {**os.environ, "IVMP_HOME": str(home), "IVMP_PREFECT_PORT": "4299", **env_extra}
    env.pop("PREFECT_API_URL", None)
    if database == "existing":
        for verb in ("start", "stop"):
            subprocess.run([str(IVMP), "server", verb], env=env, capture_output=True, check=True)
    cmd = [str(IVMP), "demo", "--store", str(store), *([] if full else ["--quick"])]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    flow_start, run_id = None, None
    assert proc.stderr is not None
    for line in proc.stderr:
        if flow_start is None and line.startswith("Prefect flow run"):
            flow_start = time.perf_counter() - t0
            run_id = line.split()[3].rstrip(":")
    out = proc.stdout.read() if proc.stdout else ""
    proc.wait()
    wall = time.perf_counter() - t0
    subprocess.run([str(IVMP), "server", "stop"], env=env, capture_output=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"demo failed ({proc.returncode}): {out[-500:]}")
    record = json.loads((store / "runs" / str(run_id) / "run.json").read_text())
    flat = json.loads((Path(record["stages"]["flatness"]["dir"]) / "summary.json").read_text())
    shutil.rmtree(home, ignore_errors=True)
    return {
        "wall_s": wall,
        "flow_start_s": flow_start or float("nan"),
        "stages": {k: v["seconds"] for k, v in record["stages"].items()},
        "flatness_mm": flat["flatness_mm"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="full resolution instead of --quick")
    ap.add_argument("--database", choices=("existing", "new"), default="existing")
    args = ap.parse_args()
    variants = {"ours": {}, "baseline (IVMP_WORKERS=1)": {"IVMP_WORKERS": "1"}}
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for rep in range(args.reps):
        for name, extra in variants.items():  # interleaved: drift hits both alike
            r = _one(extra, args.full, args.database)
            runs[name].append(r)
            print(f"rep {rep + 1} {name:<28} {r['wall_s']:6.1f} s", file=sys.stderr, flush=True)
    ours, base = (runs[v] for v in variants)
    print(f"{args.database + ' database':<30} {'ours':>8} {'baseline':>9} {'ratio':>7}")

    def row(label: str, a: float, b: float) -> None:
        print(f"{label:<30} {a:8.1f} {b:9.1f} {b / a:7.2f}")

    for label, key in (("wall s (median)", "wall_s"), ("server start s", "flow_start_s")):
        row(label, *(statistics.median(r[key] for r in rs) for rs in (ours, base)))
    row("wall s (max)", max(r["wall_s"] for r in ours), max(r["wall_s"] for r in base))
    for stage in ours[-1]["stages"]:
        row(f"  {stage} s", ours[-1]["stages"][stage], base[-1]["stages"][stage])
    flats = {r["flatness_mm"] for rs in runs.values() for r in rs}
    print(
        f"flatness identical in all {2 * args.reps} runs: {len(flats) == 1} ({flats.pop():.6f} mm)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
