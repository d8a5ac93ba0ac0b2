"""Self-calibration against the plate calibration on the simulated default scene (issue 18 item 2).

Each seed runs the rendered demo twice into one temporary store with its own Prefect server:

* plate (baseline): `ivmp demo [--quick] --seed N --json`: the simulated plate campaign
  calibrates the rig, the rig-constrained adjustment holds it (its covariance propagated);
* self (ours): the same with `--set calibrate.mode=self`: no plate campaign; the starting rig
  is the simulated cameras' nominal lens and sensor (24 mm, pixel pitch, image size; principal
  point at the centre, no distortion), the relative pose the registered stations' robust mean,
  and the rig-constrained self-calibrating adjustment refines fx, fy, cx, cy, k1, k2, p1, p2,
  k3 per camera and the relative pose; the scale comes from the scene's scale bars.

Truth is read only here, for scoring (and by the report's labelled simulation check): the
acquire stage's `truth_targets.parquet`, matched and rigidly fitted onto the estimate as the
report does (`tasks.reporting.content.simulation_check`), so the errors are in the estimate's
antenna frame (x along, y across, z normal), the frame of the reported sx, sy, sz. The fit is
rigid, not a similarity: a scale error is an error. The run's true rig (`run.json`) scores the
self-calibrated intrinsics.

Table: per-axis 3D RMSE and RMS sigma pooled over every scored point of every seed, sigma /
RMSE (1 = honest; band 0.8-1.25), self / plate ratios; flatness (bias-corrected estimate) error
against the reported u. Per seed, the self-calibrated focal and principal point errors (px)
and the distortion's error at the image corner (px).

Usage: .venv/bin/python bench/self_calibration.py [--seeds 301-305] [--full] [--store DIR]
       [--port 4297] [--set KEY=VALUE ...]
       .venv/bin/python bench/self_calibration.py --summarise LOG [LOG ...]
(the second form prints the table of the RUN lines of earlier runs; a later log's line for the
same seed and mode wins, e.g. a rerun with `--modes self`)
Quick mode takes ~1-2 min per seed and mode on an idle 2-core machine; --full ~3-5 min.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
MODES = {"plate": [], "self": ["--set", "calibrate.mode=self"]}


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def corner_distortion_px(cam: dict, true: dict) -> float:
    """Image displacement (px) between two cameras' distortion at the image corner."""
    from ivmp_core.geometry.camera_model import distort

    w, h = true["width_px"], true["height_px"]
    xy = np.array([[(w - 1) / 2.0 / true["fx_px"], (h - 1) / 2.0 / true["fy_px"]]])
    a = distort(xy, tuple(cam["dist"])) * true["fx_px"]
    b = distort(xy, tuple(true["dist"])) * true["fx_px"]
    return float(np.linalg.norm(a - b))


def intrinsic_errors(run: dict, adjust_summary: dict) -> dict[str, float]:
    """The adjusted rig's errors against the simulator's true rig (px), main camera and
    assistant: focal, principal point, distortion at the corner; the baseline (mm)."""
    true_rig = run["config"]["rig"]
    used = adjust_summary["rig_used"]
    out: dict[str, float] = {}
    for cam in ("main", "assistant"):
        t, u = true_rig[cam], used[cam]
        out[f"{cam}_df_px"] = float(u["fx_px"] - t["fx_px"])
        out[f"{cam}_dc_px"] = float(np.hypot(u["cx_px"] - t["cx_px"], u["cy_px"] - t["cy_px"]))
        out[f"{cam}_ddist_px"] = corner_distortion_px(u, t)
    out["baseline_mm"] = float(np.linalg.norm(used["t_mm"]) - np.linalg.norm(true_rig["t_mm"]))
    return out


def score_run(summary: dict, store_root: str) -> dict[str, object]:
    """Per-axis errors and sigmas of a finished demo run (its last JSON line `summary`)."""
    import pandas as pd

    from tasks.reporting.content import simulation_check
    from tasks.storage.store import Store

    store = Store(store_root)
    run = store.read_run(summary["run_id"])
    acquire = Path(store.ref_from_run(run, "acquire").dir)
    adjust = Path(store.ref_from_run(run, "adjust").dir)
    points = pd.read_parquet(adjust / "points3d.parquet")
    truth = pd.read_parquet(acquire / "truth_targets.parquet")
    errors, check = simulation_check(points, truth, summary)
    sig = points.set_index(points["target_id"].astype(str)).loc[
        errors["target_id"].astype(str), ["sx_mm", "sy_mm", "sz_mm"]
    ]
    d = errors[["dx_mm", "dy_mm", "dz_mm"]].to_numpy(dtype=float)
    adjust_summary = json.loads((adjust / "adjust_summary.json").read_text())
    return {
        "n": int(len(d)),
        "rmse": [float(v) for v in np.sqrt(np.mean(d**2, axis=0))],
        "rms_sigma": [float(v) for v in np.sqrt(np.mean(sig.to_numpy(dtype=float) ** 2, axis=0))],
        "flat_err": float(summary.get("flatness_estimate_mm", summary["flatness_corrected_mm"]))
        - float(check["true_flatness_mm"]),
        "u": float(summary["flatness_u_mm"]),
        "sigma0": float(adjust_summary["sigma0"]),
        "scale": str(adjust_summary.get("scale")),
        **intrinsic_errors(run, adjust_summary),
    }


def run_mode(seed: int, mode: str, full: bool, env: dict[str, str], sets: list[str]) -> dict:
    cmd = [sys.executable, "-m", "flows.cli", "demo", "--seed", str(seed), "--json"]
    cmd += ([] if full else ["--quick"]) + MODES[mode]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=7200)
    if out.returncode != 0:
        return {"seed": seed, "mode": mode, "error": out.stderr.strip().splitlines()[-1:]}
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    r = score_run(summary, env["IVMP_STORE"])
    return {"seed": seed, "mode": mode, "seconds": time.perf_counter() - t0, **r}


def seed_line(r: dict) -> str:
    """One run's figures on one line (`--summarise` reads it back)."""
    return "RUN " + json.dumps(r, sort_keys=True)


def _pooled(rows: list[dict], key: str) -> np.ndarray:
    n = np.array([r["n"] for r in rows], dtype=float)
    v = np.array([r[key] for r in rows], dtype=float)
    return np.sqrt((n[:, None] * v**2).sum(0) / n.sum())


def _axes(v: np.ndarray, fmt: str = "{:.4f}") -> str:
    return " / ".join(fmt.format(x) for x in v)


def print_table(rows: list[dict], mode_name: str) -> None:
    """The plate vs self table of scored runs (seeds scored in both modes only)."""
    by = {m: {r["seed"]: r for r in rows if r["mode"] == m and "error" not in r} for m in MODES}
    seeds = sorted(set(by["plate"]) & set(by["self"]))
    if not seeds:
        print("no seed scored in both modes")
        return
    stats = {}
    for m in MODES:
        rs = [by[m][s] for s in seeds]
        rmse, sig = _pooled(rs, "rmse"), _pooled(rs, "rms_sigma")
        fe = np.array([r["flat_err"] for r in rs])
        u = np.array([r["u"] for r in rs])
        stats[m] = (rmse, sig, fe, u, rs)
    print(
        f"\n## {mode_name} demos, seeds {', '.join(map(str, seeds))}: plate vs self-calibration\n"
    )
    print(
        "| figure (x along / y across / z normal) | plate (baseline) | self (ours) | self / plate |"
    )
    print("|---|---|---|---|")
    (pr, ps, pf, pu, prs), (sr, ss, sf, su, srs) = stats["plate"], stats["self"]
    print(f"| 3D RMSE, mm | {_axes(pr)} | {_axes(sr)} | {_axes(sr / pr, '{:.2f}')} |")
    print(f"| RMS sigma, mm | {_axes(ps)} | {_axes(ss)} | {_axes(ss / ps, '{:.2f}')} |")
    print(
        f"| sigma / RMSE (0.8-1.25) | {_axes(ps / pr, '{:.2f}')} | {_axes(ss / sr, '{:.2f}')} | |"
    )
    rp, rsf = float(np.sqrt(np.mean(pf**2))), float(np.sqrt(np.mean(sf**2)))
    print(f"| flatness error RMS, mm | {rp:.4f} | {rsf:.4f} | {rsf / rp:.2f} |")
    print(
        f"| mean flatness u, mm | {pu.mean():.4f} | {su.mean():.4f} | {su.mean() / pu.mean():.2f} |"
    )
    print(f"| u / RMS flatness error | {pu.mean() / rp:.2f} | {su.mean() / rsf:.2f} | |")
    print(f"| |flatness error| <= 2u | {int(np.sum(np.abs(pf) <= 2 * pu))}/{len(seeds)} | "
          f"{int(np.sum(np.abs(sf) <= 2 * su))}/{len(seeds)} | |")  # fmt: skip
    print(
        f"| sigma0 (mean) | {np.mean([r['sigma0'] for r in prs]):.2f} | "
        f"{np.mean([r['sigma0'] for r in srs]):.2f} | |"
    )
    print("\nPer seed (self): RMSE x/y/z mm; sigma/RMSE; flatness err / u; adjusted rig - true rig")
    print(
        "(focal px, principal point px, distortion at the corner px; main; assistant; baseline mm)\n"
    )
    print(
        "| seed | RMSE self | RMSE plate | sigma/RMSE self | flat err / u self | rig errors self | rig errors plate |"
    )
    print("|---|---|---|---|---|---|---|")
    for s in seeds:
        a, b = by["self"][s], by["plate"][s]

        def rig(r: dict) -> str:
            return (
                f"{r['main_df_px']:+.2f}, {r['main_dc_px']:.2f}, {r['main_ddist_px']:.2f}; "
                f"{r['assistant_df_px']:+.2f}, {r['assistant_dc_px']:.2f}, "
                f"{r['assistant_ddist_px']:.2f}; {r['baseline_mm']:+.3f}"
            )

        ratio = np.array(a["rms_sigma"]) / np.array(a["rmse"])
        print(
            f"| {s} | {_axes(np.array(a['rmse']))} | {_axes(np.array(b['rmse']))} | "
            f"{_axes(ratio, '{:.2f}')} | {a['flat_err']:+.4f} / {a['u']:.4f} | {rig(a)} | {rig(b)} |"
        )


def rows_from_logs(paths: list[str]) -> list[dict]:
    rows: dict[tuple[int, str], dict] = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            if line.startswith("RUN "):
                r = json.loads(line[4:])
                rows[(r["seed"], r["mode"])] = r  # a later log's rerun wins
    return list(rows.values())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="301-305", help="first-last (inclusive)")
    ap.add_argument("--full", action="store_true", help="full camera resolution (slow)")
    ap.add_argument("--store", default=None, help="store root (default: a temporary folder)")
    ap.add_argument("--port", type=int, default=4297, help="port of this bench's Prefect server")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--modes", default="plate,self", help="which runs per seed (plate,self)")
    ap.add_argument("--summarise", nargs="+", metavar="LOG", help="table of earlier runs' logs")
    args = ap.parse_args()
    name = "full-resolution" if args.full else "quick"
    if args.summarise:
        print_table(rows_from_logs(args.summarise), name)
        return 0
    root = Path(args.store or tempfile.mkdtemp(prefix="ivmp-selfcal-"))
    env = {
        **os.environ,
        "IVMP_STORE": str(root / "store"),
        "IVMP_HOME": str(root / "home"),
        "IVMP_PREFECT_PORT": str(args.port),
    }
    env.pop("PREFECT_API_URL", None)
    print(f"plate vs self-calibration, rendered {name} demos, store {root}", flush=True)
    rows = []
    try:
        for seed in _seeds(args.seeds):
            for mode in args.modes.split(","):
                r = run_mode(seed, mode, args.full, env, args.set)
                rows.append(r)
                print(seed_line(r), flush=True)
    finally:
        subprocess.run(
            [sys.executable, "-m", "flows.cli", "server", "stop"], env=env, cwd=ROOT, check=False
        )
    print_table(rows, name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
