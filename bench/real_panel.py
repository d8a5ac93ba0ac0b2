"""Internal checks of a real campaign without its reference (the paper's Table 2 on real data).

    .venv/bin/python bench/real_panel.py [--images DIR] [--config FILE] [--run RUN_ID]
        [--halves ODD EVEN | --no-halves] [--weaken S,S] [--draws 30]   (IVMP_STORE: the store)

Runs (or reuses, `--run`) the whole campaign through `ivmp reprocess`, then the two halves of its
frames (odd-numbered stations vs even-numbered ones, each as an independent run from its own
images, its own self-calibration) and prints:

1. split-half repeatability: per-axis RMS of the coordinate differences of the targets both
   halves measured, after a 7-parameter similarity (the scale of a self-calibrated run without a
   bar is arbitrary; `ivmp compare` aligns such runs so) and after a rigid fit, against the
   sigmas the two runs report (ratio reported / actual: 1 is honest, < 1 overstated precision);
   the two flatness figures, their difference (in one half's units) against their reported u;
2. sigma0 and the image residuals against the extraction's sigma_px, per camera;
3. the relative pose: the stations' spread about the robust mean (reconstruct) and how far the
   adjustment moved it;
4. registration for real code density (`--weaken S,S`): two stations' coded observations deleted
   except two codes, reconstructed again in-process: registered, how, pose and targets against
   the untouched reconstruction (`bench/real_network.py`);
5. rig-constrained vs independent poses: the same used observations adjusted again both ways
   by pycolmap (intrinsics held at the run's), points after a similarity, sigma0, RMS;
6. a Monte Carlo of the run's flatness u (`--draws`, `bench/real_monte_carlo.py`): the run's
   solution as truth, noise as its covariance assumes, IVMP's own adjust per draw.
Everything is scale-free (relative units, nominal baseline) when the config gives no bar or
distance. Needs ../shared/data (the MMVII panel).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from real_monte_carlo import monte_carlo, print_monte_carlo  # noqa: E402
from real_network import (  # noqa: E402
    print_rig_vs_independent,
    print_weakened,
    rig_vs_independent,
    stage_dirs,
    weakened_registration,
)

from ivmp_core.flatness.comparison import fit_similarity  # noqa: E402

IMAGES = ROOT.parent / "shared" / "data" / "circ_coded_panel_mmvii" / "images"
CONFIG = ROOT / "configs" / "datasets" / "circ_coded_panel.toml"
PAIR = r"(?P<camera>\d{3})_(?P<frame>\d{4})"


def _ivmp(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "flows.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=os.environ.copy(),
    )
    if out.returncode != 0:
        raise SystemExit(f"ivmp {' '.join(args)} failed: {out.stderr.strip()[-800:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _reprocess(folder: Path, config: Path) -> str:
    return _ivmp("reprocess", str(folder), "--config", str(config), "--json")["run_id"]


def _stage_dir(run_id: str, stage: str) -> Path:
    store = Path(os.environ.get("IVMP_STORE", ROOT / "artifacts"))
    record = json.loads((store / "runs" / run_id / "run.json").read_text())
    return Path(record["stages"][stage]["dir"])


def _points(run_id: str) -> pd.DataFrame:
    p = pd.read_parquet(_stage_dir(run_id, "adjust") / "points3d.parquet")
    return p.set_index("target_id")


def _similarity(a: np.ndarray, b: np.ndarray, scale: bool) -> np.ndarray:
    """a mapped onto b by the least-squares similarity (Umeyama) or rigid transform."""
    ca, cb = a.mean(0), b.mean(0)
    u, s, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    k = (s * np.diag(d)).sum() / ((a - ca) ** 2).sum() if scale else 1.0
    return k * (a - ca) @ r.T + cb


def _halves(images: Path, tmp: Path) -> tuple[Path, Path]:
    frames = sorted({p.name.split("_")[1] for p in images.glob("*.tif")})
    out = []
    for name, keep in (("odd", frames[0::2]), ("even", frames[1::2])):
        folder = tmp / name
        folder.mkdir()
        for p in images.glob("*.tif"):
            if p.name.split("_")[1] in keep:
                os.symlink(p, folder / p.name)
        out.append(folder)
    return out[0], out[1]


def split_half(run_a: str, run_b: str) -> None:
    a, b = _points(run_a), _points(run_b)
    # Coded targets only: an uncoded target's label is generated per run (`ivmp compare`
    # matches those by position; here the comparison must not depend on that matching).
    common = [
        t
        for t in a.index
        if str(t).isdigit() and t in b.index and a.at[t, "on_surface"] and b.at[t, "on_surface"]
    ]
    xa = a.loc[common, ["x_mm", "y_mm", "z_mm"]].to_numpy()
    xb = b.loc[common, ["x_mm", "y_mm", "z_mm"]].to_numpy()
    # Each half has its own nominal scale: odd's lengths in even's units multiply by s_ab.
    s_ab = fit_similarity(xa, xb).scale
    sa = a.loc[common, ["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    sb = b.loc[common, ["sx_mm", "sy_mm", "sz_mm"]].to_numpy()
    print(f"\n1. split-half repeatability: {len(common)} coded surface targets in both halves")
    print(
        "| alignment | RMS dx | RMS dy | RMS dz | reported sqrt(sA^2+sB^2) x/y/z | reported/actual x/y/z |"
    )
    print("|---|---|---|---|---|---|")
    for label, scale in (("similarity (7 par.)", True), ("rigid (no scale)", False)):
        d = _similarity(xa, xb, scale) - xb
        rms = np.sqrt(np.mean(d**2, axis=0))
        rep = np.sqrt(np.mean((s_ab if scale else 1.0) ** 2 * sa**2 + sb**2, axis=0))
        ratio = rep / rms
        print(
            f"| {label} | {rms[0]:.4f} | {rms[1]:.4f} | {rms[2]:.4f} | "
            f"{rep[0]:.4f} / {rep[1]:.4f} / {rep[2]:.4f} | "
            f"{ratio[0]:.2f} / {ratio[1]:.2f} / {ratio[2]:.2f} |"
        )
    fa = json.loads((_stage_dir(run_a, "flatness") / "summary.json").read_text())
    fb = json.loads((_stage_dir(run_b, "flatness") / "summary.json").read_text())
    ua, ub = fa.get("flatness_u_mm") or np.nan, fb.get("flatness_u_mm") or np.nan
    # In even's units: the two scale-free halves differ in size by their nominal baselines.
    u = np.hypot(s_ab * ua, ub)
    diff = s_ab * fa["flatness_mm"] - fb["flatness_mm"]
    print(
        f"\nflatness odd {fa['flatness_mm']:.4f} (u {ua:.4f}), even {fb['flatness_mm']:.4f} "
        f"(u {ub:.4f}), each in its own units; odd in even's units x {s_ab:.5f}: "
        f"difference {diff:+.4f}, sqrt(uA^2+uB^2) {u:.4f}, ratio |diff|/u {abs(diff) / u:.2f}; "
        f"excluded odd {fa.get('excluded_target_ids')}, even {fb.get('excluded_target_ids')}; "
        f"scale {fa.get('scale')}"
    )


def residuals(run_id: str) -> None:
    adj = _stage_dir(run_id, "adjust")
    s = json.loads((adj / "adjust_summary.json").read_text())
    res = pd.read_parquet(adj / "residuals.parquet")
    res = res[res["used"]]
    res["camera"] = np.where(res["image_id"].str.endswith("main"), "main", "assistant")
    print(f"\n2. sigma0 {s['sigma0']:.3f} (a posteriori / extraction's sigma_px), "
          f"{s['n_observations']} observations, {s['n_rejected']} rejected")  # fmt: skip
    print("| camera | RMS du px | RMS dv px | median sigma_px (extraction) | RMS / sigma |")
    print("|---|---|---|---|---|")
    for cam, g in res.groupby("camera"):
        rms = np.sqrt(np.mean(g["du_px"] ** 2)), np.sqrt(np.mean(g["dv_px"] ** 2))
        sig = float(np.median(g["sigma_px"]))
        print(f"| {cam} | {rms[0]:.4f} | {rms[1]:.4f} | {sig:.4f} | {np.mean(rms) / sig:.2f} |")


def relative_pose(run_id: str) -> None:
    rec = _stage_dir(run_id, "reconstruct")
    path = rec / "relative_pose_stations.json"
    print("\n3. relative pose of the two cameras")
    if not path.is_file():
        print("(not self-calibrated: the rig came from a calibration)")
        return
    r = json.loads(path.read_text())
    st = pd.DataFrame(r["stations"])
    print(
        f"stations with an estimate {len(st)}, used {int(st['used'].sum())}; spread of the used "
        f"about the robust mean: rotation {r['rotation_spread_deg']:.3f} deg RMS, translation "
        f"direction {r['direction_spread_deg']:.3f} deg RMS; rejected stations "
        f"{st.loc[~st['used'], 'station_id'].tolist()} (rotation off "
        f"{np.round(st.loc[~st['used'], 'rotation_off_deg'], 2).tolist()} deg)"
    )
    start = json.loads((rec / "rig_initial.json").read_text())["assistant_from_main"]
    final = json.loads((_stage_dir(run_id, "adjust") / "adjust_summary.json").read_text())[
        "rig_used"
    ]
    r0, r1 = np.asarray(start["R"]), np.asarray(final["R"])
    ang = np.degrees(np.arccos(np.clip((np.trace(r0.T @ r1) - 1) / 2, -1, 1)))
    t0, t1 = np.asarray(start["t_mm"]), np.asarray(final["t_mm"])
    dirs = np.degrees(np.arccos(np.clip(t0 @ t1 / np.linalg.norm(t0) / np.linalg.norm(t1), -1, 1)))
    print(
        f"the adjustment moved it by {ang:.3f} deg (rotation) and {dirs:.3f} deg (direction); "
        f"baseline {np.linalg.norm(t0):.1f} -> {np.linalg.norm(t1):.1f} (nominal units); "
        f"focal main {final['main']['fx_px']:.1f} px, assistant {final['assistant']['fx_px']:.1f} px"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path, default=IMAGES)
    ap.add_argument("--config", type=Path, default=CONFIG)
    ap.add_argument("--run", default=None, help="reuse this run of the whole campaign")
    ap.add_argument("--halves", nargs=2, default=None, metavar="RUN", help="reuse odd/even runs")
    ap.add_argument("--no-halves", action="store_true", help="skip the split-half runs")
    ap.add_argument(
        "--weaken",
        default="auto",
        metavar="S,S",
        help="stations whose coded observations are deleted except 2 codes for check 4 "
        "(default: the two with most codes, the first station aside)",
    )
    ap.add_argument(
        "--draws", type=int, default=30, help="Monte Carlo draws of check 6 (0: skip it)"
    )
    args = ap.parse_args()
    if not args.images.is_dir():
        raise SystemExit(f"{args.images}: not present (see ../shared/data/README.md)")
    full = args.run or _reprocess(args.images, args.config)
    print(f"whole campaign: run {full}")
    residuals(full)
    relative_pose(full)
    store = Path(os.environ.get("IVMP_STORE", ROOT / "artifacts"))
    dirs = stage_dirs(store, full)
    stations = None if args.weaken == "auto" else [int(s) for s in args.weaken.split(",")]
    print_weakened(weakened_registration(dirs, stations))
    print_rig_vs_independent(rig_vs_independent(dirs))
    if args.draws:
        reported = json.loads((dirs["flatness"] / "summary.json").read_text())
        print_monte_carlo(monte_carlo(dirs, args.draws, seed=0), reported)
    if args.no_halves:
        return
    if args.halves:
        odd, even = args.halves
    else:
        with tempfile.TemporaryDirectory() as tmp:
            fo, fe = _halves(args.images, Path(tmp))
            odd, even = _reprocess(fo, args.config), _reprocess(fe, args.config)
    print(f"\nhalves: odd {odd}, even {even}")
    split_half(odd, even)


if __name__ == "__main__":
    main()
