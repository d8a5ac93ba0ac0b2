"""Coverage of the 95 % flatness interval on rendered demo runs (full chain), scored per run.

Each seed runs `ivmp demo [--quick] --seed N --json` (render, extract, calibrate, reconstruct,
adjust, flatness, report) into one temporary store with its own Prefect server, and reads the
report's simulation check: the true flatness of the measured targets (simulator truth, read
only here and by that labelled check). Scored per run:

* ours: the product's interval `flatness_ci95_mm` (bias-corrected, noise-dominated rule);
* baseline: GUM S1's plain probabilistically symmetric interval of the draws
  (`flatness_mc_interval_mm`);
* u against the actual scatter: the mean reported u beside the standard deviation of
  (estimate - truth) over the seeds (ratio < 1: u understated).

With 20 seeds a true 95 % coverage shows 17-20 covered (binomial probability of <= 16 is 1.6 %);
the table gives the binomial probability of the observed count or fewer under 95 %.

Usage: .venv/bin/python bench/coverage_rendered.py [--seeds 31-50] [--full] [--store DIR]
       [--port 4291] [--set KEY=VALUE ...] [--scene configs/scenes/waves_6m.toml]
       .venv/bin/python bench/coverage_rendered.py --rescore [adjust] --store DIR [--full] [--port P]
       .venv/bin/python bench/coverage_rendered.py [--full] --summarise LOG [LOG ...]
(the --rescore form reruns the flatness and report stages of the demo runs already stored in
DIR with the current code: a change of the interval's model scored without rendering again;
`--rescore adjust` reruns from the adjust stage, for a change of the adjustment;
`--rescore calibrate --set calibrate.mode=self` self-calibrates the stored images; the
--summarise form prints the table of the seed lines of earlier runs, e.g. one seed range split
over several processes with their own --store and --port)
Quick mode takes ~1 min per seed on an idle 2-core machine (longer when shared); --full is
~10x that.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def binomial_cdf(k: int, n: int, p: float = 0.95) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    return float(sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1)))


def run_seed(
    seed: int, full: bool, env: dict[str, str], sets: list[str], scene: str | None = None
) -> dict[str, object]:
    cmd = [sys.executable, "-m", "flows.cli", "demo", "--seed", str(seed), "--json"]
    cmd += [] if full else ["--quick"]
    cmd += ["--scene", str(Path(scene).resolve())] if scene else []
    for s in sets:
        cmd += ["--set", s]
    return scored_run(seed, cmd, env)


def scored_run(seed: int, cmd: list[str], env: dict[str, str]) -> dict[str, object]:
    """Run one `ivmp` command that prints a run summary as JSON, and score its report."""
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=7200)
    if out.returncode != 0:
        return {"seed": seed, "error": out.stderr.strip().splitlines()[-1:]}
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    report = json.loads((Path(summary["report"]).parent / "report.json").read_text())
    sim = report.get("simulation_check") or {}
    true = sim.get("true_flatness_mm")
    lo, hi = summary["flatness_ci95_mm"]
    mlo, mhi = summary["flatness_mc_interval_mm"]
    return {
        "seed": seed,
        "true_mm": true,
        "raw_mm": summary["flatness_mm"],
        "estimate_mm": summary.get("flatness_estimate_mm", summary["flatness_corrected_mm"]),
        "u_mm": summary["flatness_u_mm"],
        "ci95_mm": (lo, hi),
        "covered": sim.get("ci95_covers_truth"),
        "baseline_covered": None if true is None else bool(mlo <= true <= mhi),
        "draws": summary.get("flatness_draws"),
        # The plan stage's prediction and the acquisition's simulated clock (contract 15; a
        # rescore reruns no plan stage, so they may be missing).
        "predicted_u_mm": summary.get("predicted_flatness_u_mm"),
        "predicted_acquisition_s": summary.get("predicted_acquisition_s"),
        "campaign_s": summary.get("campaign_s"),
        "seconds": time.perf_counter() - t0,
    }


def _plan_figures(r: dict[str, object]) -> str:
    """The seed line's prediction and clock, when the run had a plan stage."""
    if r.get("predicted_u_mm") is None or r.get("campaign_s") is None:
        return ""
    return (
        f"  predicted u {float(r['predicted_u_mm']):.4f}"  # type: ignore[arg-type]
        f"  acquisition {float(r['predicted_acquisition_s']):.0f} s predicted,"  # type: ignore[arg-type]
        f" {float(r['campaign_s']):.0f} s clock"  # type: ignore[arg-type]
    )


def stored_demo_runs(store: Path) -> dict[int, str]:
    """The demo runs of a store made by this bench, by seed (the last completed run per seed;
    reruns, e.g. earlier rescores, are left out)."""
    runs: dict[int, str] = {}
    for path in sorted((store / "runs").glob("*/run.json")):
        run = json.loads(path.read_text())
        cmd = run.get("command") or []
        if run.get("parent_run") or "demo" not in cmd or run.get("status") != "complete":
            continue
        runs[int(cmd[cmd.index("--seed") + 1])] = run["run_id"]
    return runs


def rescore_seed(
    seed: int, run_id: str, env: dict[str, str], sets: list[str], stage: str = "flatness"
) -> dict[str, object]:
    """Rerun a stored demo run from ``stage`` (flatness, adjust or calibrate) with the current code, and
    score it: the interval's model or the adjustment can be changed and checked without
    rendering again."""
    cmd = [sys.executable, "-m", "flows.cli", "rerun", run_id, "--from", stage, "--json"]
    for s in sets:
        cmd += ["--set", s]
    return scored_run(seed, cmd, env)


def print_table(mode: str, ok: list[dict[str, object]]) -> None:
    """The coverage table of scored runs (keys true_mm, raw_mm, estimate_mm, u_mm, covered,
    baseline_covered)."""
    n = len(ok)
    k = sum(bool(r["covered"]) for r in ok)
    kb = sum(bool(r["baseline_covered"]) for r in ok)
    err = np.array([float(r["estimate_mm"]) - float(r["true_mm"]) for r in ok])  # type: ignore[arg-type]
    raw = np.array([float(r["raw_mm"]) - float(r["true_mm"]) for r in ok])  # type: ignore[arg-type]
    u = np.array([float(r["u_mm"]) for r in ok])  # type: ignore[arg-type]
    sd = float(np.sqrt(np.mean(err**2)))
    print()
    print(f"| {mode} demos, {n} seeds | ours (bias-corrected) | GUM S1 plain interval |")
    print("|---|---|---|")
    print(f"| covered | {k}/{n} ({100 * k / n:.0f} %) | {kb}/{n} ({100 * kb / n:.0f} %) |")
    print(f"| P(<= covered if 95 %) | {binomial_cdf(k, n):.3f} | {binomial_cdf(kb, n):.3f} |")
    print(f"| mean estimate - true, mm | {err.mean():+.4f} | raw {raw.mean():+.4f} |")
    print(f"| RMS (estimate - true), mm | {sd:.4f} | raw {float(np.sqrt(np.mean(raw**2))):.4f} |")
    print(f"| mean reported u, mm | {u.mean():.4f} | |")
    print(f"| u / RMS error (1: honest) | {u.mean() / sd:.2f} | |")
    pred = [float(r["predicted_u_mm"]) for r in ok if r.get("predicted_u_mm") is not None]  # type: ignore[arg-type]
    if len(pred) == n and n > 1:
        spread = float(np.std(err, ddof=1))
        print(f"| plan's predicted u, mm | {np.mean(pred):.4f} | |")
        print(f"| standard deviation of (estimate - true), mm | {spread:.4f} | |")
        print(
            f"| predicted u / that spread (issue 20: 0.8-1.25) | {np.mean(pred) / spread:.2f} | |"
        )
    clock = [
        (float(r["predicted_acquisition_s"]), float(r["campaign_s"]))  # type: ignore[arg-type]
        for r in ok
        if r.get("predicted_acquisition_s") is not None and r.get("campaign_s") is not None
    ]
    if clock:
        ratio = np.array([a / b for a, b in clock])
        print(
            f"| predicted acquisition / simulated clock | {ratio.mean():.3f}"
            f" ({ratio.min():.3f}-{ratio.max():.3f}) | |"
        )


SEED_LINE = re.compile(
    r"^seed\s+(?P<seed>\d+)\s+true (?P<true>\S+)\s+raw (?P<raw>\S+)\s+estimate (?P<est>\S+)"
    r"\s+u (?P<u>\S+)\s+95 % \[\S+, \S+\]\s+covered (?P<cov>\w+)\s+GUM-S1 (?P<base>\w+)"
)


def rows_from_logs(paths: list[str]) -> list[dict[str, object]]:
    """The per-seed lines of earlier runs of this bench (one seed range split over several
    processes), first line per seed."""
    rows: dict[int, dict[str, object]] = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            m = SEED_LINE.match(line)
            if m and int(m["seed"]) not in rows:
                rows[int(m["seed"])] = {
                    "seed": int(m["seed"]),
                    "true_mm": float(m["true"]),
                    "raw_mm": float(m["raw"]),
                    "estimate_mm": float(m["est"]),
                    "u_mm": float(m["u"]),
                    "covered": m["cov"] == "True",
                    "baseline_covered": m["base"] == "True",
                }
    return [rows[k] for k in sorted(rows)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="31-50", help="first-last (inclusive)")
    ap.add_argument("--full", action="store_true", help="full camera resolution (slow)")
    ap.add_argument("--store", default=None, help="store root (default: a temporary folder)")
    ap.add_argument("--port", type=int, default=4291, help="port of this bench's Prefect server")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--scene", default=None, help="scene TOML of the demos (default: the default)")
    ap.add_argument(
        "--rescore",
        nargs="?",
        const="flatness",
        choices=["flatness", "adjust", "calibrate"],
        help="rerun the demo runs already in --store from this stage (default flatness; current "
        "code); calibrate with --set calibrate.mode=self self-calibrates the same images",
    )
    ap.add_argument(
        "--summarise",
        nargs="+",
        metavar="LOG",
        help="only print the table of the seed lines in these logs of earlier runs",
    )
    args = ap.parse_args()
    if args.summarise:
        logged = rows_from_logs(args.summarise)
        seeds = ", ".join(str(r["seed"]) for r in logged)
        print(f"{len(logged)} seeds from {len(args.summarise)} log(s): {seeds}")
        if logged:
            print_table("full" if args.full else "quick", logged)
        return 0 if logged else 1
    root = Path(args.store or tempfile.mkdtemp(prefix="ivmp-coverage-"))
    env = {
        **os.environ,
        "IVMP_STORE": str(root / "store"),
        "IVMP_HOME": str(root / "home"),
        "IVMP_PREFECT_PORT": str(args.port),
    }
    env.pop("PREFECT_API_URL", None)
    mode = "full" if args.full else "quick"
    print(f"coverage of the 95 % interval, rendered {mode} demos, store {root}", flush=True)
    rows = []
    stored = stored_demo_runs(root / "store") if args.rescore else {}
    seeds = sorted(stored) if args.rescore else _seeds(args.seeds)
    if args.rescore:
        print(f"rescoring {len(stored)} stored runs (rerun from {args.rescore})", flush=True)
    try:
        for seed in seeds:
            if args.rescore:
                r = rescore_seed(seed, stored[seed], env, args.set, args.rescore)
            else:
                r = run_seed(seed, args.full, env, args.set, args.scene)
            rows.append(r)
            if "error" in r:
                print(f"seed {seed}: FAILED {r['error']}", flush=True)
                continue
            lo, hi = r["ci95_mm"]  # type: ignore[misc]
            print(
                f"seed {seed:3d}  true {r['true_mm']:.4f}  raw {r['raw_mm']:.4f}  estimate"
                f" {r['estimate_mm']:.4f}  u {r['u_mm']:.4f}  95 % [{lo:.4f}, {hi:.4f}]"
                f"  covered {r['covered']}  GUM-S1 {r['baseline_covered']}  draws {r['draws']}"
                f"{_plan_figures(r)}  {r['seconds']:.0f} s",
                flush=True,
            )
    finally:
        subprocess.run(
            [sys.executable, "-m", "flows.cli", "server", "stop"], env=env, cwd=ROOT, check=False
        )
    ok = [r for r in rows if "error" not in r and r["covered"] is not None]
    if not ok:
        print("no scored run")
        return 1
    print_table(mode, ok)
    failed = len(rows) - len(ok)
    if failed:
        print(f"\n{failed} run(s) failed or could not be scored")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
