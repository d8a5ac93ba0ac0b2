"""Design speed: `ivmp plan [--target-u-mm U] --json` at a baseline revision against this tree.

For each design target (none = the default plan's prediction) the table gives the stations,
the predicted flatness u and the campaign time of both, and the CPU seconds of the whole
command (the child process's user + system time), as ratios, in one run. The baseline is the
tree of a git revision (default: fe54843, where issue 20's design-speed work started),
extracted with `git archive` into a temporary directory and run with this venv's Python; a
third column runs it with OpenBLAS on one thread (OPENBLAS_NUM_THREADS=1), which separates the
thread setting from the code changes (this tree holds BLAS to one thread in the plan stage).

    .venv/bin/python bench/design_speed.py [--baseline REV] [--targets none,0.003,0.002]
        [--scene FILE] [--no-one-thread]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_plan(tree: Path, target: str, scene: str | None, env_extra: dict[str, str]) -> dict:
    """The plan's JSON and the CPU seconds of `python -m flows.cli plan ...` run in ``tree``."""
    cmd = [sys.executable, "-m", "flows.cli", "plan", "--json"]
    if target != "none":
        cmd += ["--target-u-mm", target]
    if scene:
        cmd += ["--scene", str(Path(scene).resolve())]
    env = {**os.environ, "PYTHONPATH": str(tree), **env_extra}
    before = os.times()
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    after = os.times()
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: {' '.join(cmd[2:])} failed: {proc.stderr.strip()[-300:]}")
    out = json.loads(proc.stdout)
    out["cpu_s"] = (after.children_user - before.children_user) + (
        after.children_system - before.children_system
    )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="fe54843")
    ap.add_argument("--targets", default="none,0.003,0.002")
    ap.add_argument("--scene", default=None)
    ap.add_argument("--no-one-thread", action="store_true")
    args = ap.parse_args()
    targets = args.targets.split(",")
    with tempfile.TemporaryDirectory(prefix="ivmp_base_") as tmp:
        base = Path(tmp)
        archive = subprocess.run(
            ["git", "archive", args.baseline], cwd=ROOT, capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        rows = []
        for t in targets:
            print(f"target {t}: baseline ...", file=sys.stderr, flush=True)
            b = run_plan(base, t, args.scene, {})
            b1 = None
            if not args.no_one_thread:
                print(f"target {t}: baseline, one BLAS thread ...", file=sys.stderr, flush=True)
                b1 = run_plan(base, t, args.scene, {"OPENBLAS_NUM_THREADS": "1"})
            print(f"target {t}: ours ...", file=sys.stderr, flush=True)
            o = run_plan(ROOT, t, args.scene, {})
            rows.append((t, b, b1, o))
    print(f"baseline {args.baseline} vs this tree; CPU s = user + system of the whole command\n")
    print(
        "| target mm | stations (base / ours) | predicted u mm (base / ours) | campaign s (base / "
        "ours) | CPU s base | CPU s base, 1 BLAS thread | CPU s ours | ours / base | "
        "ours / base 1-thread |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for t, b, b1, o in rows:
        c1 = f"{b1['cpu_s']:.1f}" if b1 else "-"
        r1 = f"{o['cpu_s'] / b1['cpu_s']:.2f}" if b1 else "-"
        print(
            f"| {t} | {b['n_stations']} / {o['n_stations']} | "
            f"{b['predicted_flatness_u_mm']:.6f} / {o['predicted_flatness_u_mm']:.6f} | "
            f"{b['predicted_campaign_s']:.1f} / {o['predicted_campaign_s']:.1f} | "
            f"{b['cpu_s']:.1f} | {c1} | {o['cpu_s']:.1f} | {o['cpu_s'] / b['cpu_s']:.2f} | {r1} |"
        )
    if rows and rows[0][2] is not None:
        print("\nbaseline on one BLAS thread against ours (same arithmetic up to round-off):")
        for t, _, b1, o in rows:
            assert b1 is not None
            du = o["predicted_flatness_u_mm"] / b1["predicted_flatness_u_mm"] - 1.0
            same = o["n_stations"] == b1["n_stations"] and o["design_moves"] == b1["design_moves"]
            print(f"  target {t}: same design {same}, u relative difference {du:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
