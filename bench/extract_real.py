"""Extraction on real photographs: MMVII's CERN-coded panel (39 frames, 2000 x 1333).

    .venv/bin/python bench/extract_real.py [--family auto] [--images N] [--every K]
        [--baseline REV [--baseline-params JSON]]

Prints four tables, no truth needed (the independent reference is held back):

1. per image: coded / uncoded targets, rejections by reason, rings left uncoded by reason,
   CPU ms; the plain OpenCV baseline (`cv2.SimpleBlobDetector`, light blobs, default
   thresholds) on the same grey image: blobs, CPU ms; ratios ours / baseline;
2. the run's code family choice (`ivmp_core.targets.family_choice`) with each family's
   consistent decodes;
3. code consistency (`ivmp_core.targets.code_consistency`): distinct numbers, decodes, numbers
   read twice in one image (before / after the duplicate rule), image pairs mapped by a RANSAC
   homography, residual percentiles, numbers off the plane in most pairs (the raised targets),
   suspect observations (a number off in its image's pairs while it fits elsewhere);
4. centring precision without a reference: sigma_px from the ellipse-fit residuals
   (percentiles), and the centre shift when the edges are found on a smoothed patch
   (``edge_smoothing_px`` 0 -> 1, a different edge threshold) on every ``--every``-th image,
   RMS per axis, for the coded and the uncoded dots;
5. with ``--baseline REV``: the extraction of git revision REV (its ``ivmp_core`` and ``tasks``,
   exported to a temporary folder and run in a subprocess with ``--baseline-params``, default
   MMVII's config before this bench's revision: ``{"code_family": "cern14"}``) on the same
   images in the same run, image by image in turn with ours, so that both see the same load:
   targets, decodes, distinct numbers, sigma_px median, CPU per frame (thread time), and the
   ratios ours / baseline. Ours uses the dataset config's ``[extract]``
   (configs/datasets/circ_coded_panel.toml) with ``code_family`` from ``--family``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ivmp_core.targets.code_consistency import check_consistency  # noqa: E402
from ivmp_core.targets.detection import ExtractionParams, extract_targets  # noqa: E402
from ivmp_core.targets.family_choice import choose_family  # noqa: E402
from tasks.sources.image_files import read_image  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "circ_coded_panel_mmvii" / "images"
CONFIG = ROOT / "configs" / "datasets" / "circ_coded_panel.toml"

# Runs in the exported baseline tree: one image path per stdin line, one JSON line back.
_WORKER = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
from ivmp_core.targets.detection import ExtractionParams, extract_targets
from tasks.sources.image_files import read_image
params = ExtractionParams(**json.loads(sys.argv[2]))
for line in sys.stdin:
    image = read_image(line.strip())
    c0 = time.thread_time()
    t = extract_targets(image, params).targets
    cpu = time.thread_time() - c0
    codes = [int(c) for c in t["code_id"].dropna()]
    print(json.dumps({"cpu_s": cpu, "targets": len(t), "codes": codes,
                      "sigma": [float(x) for x in t["sigma_px"]]}), flush=True)
"""


class Baseline:
    """The extraction of another git revision, in a subprocess fed one image at a time."""

    def __init__(self, rev: str, params: dict) -> None:
        self.dir = tempfile.TemporaryDirectory(prefix="ivmp_baseline_")
        archive = subprocess.run(
            ["git", "archive", rev, "ivmp_core", "tasks"], cwd=ROOT, capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", self.dir.name], input=archive, check=True)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _WORKER, self.dir.name, json.dumps(params)],
            cwd=self.dir.name,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def extract(self, path: Path) -> dict:
        assert self.proc.stdin and self.proc.stdout
        self.proc.stdin.write(f"{path}\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait()
        self.dir.cleanup()


def _comparison(rev: str, ours: list[dict], base: list[dict]) -> None:
    print(f"\n## ours vs the extraction of {rev} (same images, same run)\n")
    print(f"| figure | {rev} | ours | ours / {rev} |")
    print("|---|---|---|---|")

    def row(name: str, b: float, o: float, fmt: str = ".0f") -> None:
        print(f"| {name} | {b:{fmt}} | {o:{fmt}} | {o / b if b else float('nan'):.2f} |")

    for label, key in (("targets", "targets"),):
        row(label, sum(r[key] for r in base), sum(r[key] for r in ours))
    row("decodes", sum(len(r["codes"]) for r in base), sum(len(r["codes"]) for r in ours))
    row(
        "distinct numbers",
        len({c for r in base for c in r["codes"]}),
        len({c for r in ours for c in r["codes"]}),
    )
    row(
        "sigma_px median",
        float(np.median([x for r in base for x in r["sigma"]])),
        float(np.median([x for r in ours for x in r["sigma"]])),
        ".4f",
    )
    row(
        "CPU per frame, median s",
        float(np.median([r["cpu_s"] for r in base])),
        float(np.median([r["cpu_s"] for r in ours])),
        ".3f",
    )
    row("CPU all frames, s", sum(r["cpu_s"] for r in base), sum(r["cpu_s"] for r in ours), ".1f")


def _baseline(grey: np.ndarray) -> tuple[int, float]:
    params = cv2.SimpleBlobDetector_Params()
    params.filterByColor, params.blobColor = True, 255
    params.minArea = 10.0
    detector = cv2.SimpleBlobDetector_create(params)
    c0 = time.thread_time()
    found = detector.detect(grey)
    return len(found), time.thread_time() - c0


def _shift_rms(a: pd.DataFrame, b: pd.DataFrame) -> tuple[float, float, int]:
    if not len(a) or not len(b):
        return float("nan"), float("nan"), 0
    tree = cKDTree(b[["u_px", "v_px"]].to_numpy())
    d, j = tree.query(a[["u_px", "v_px"]].to_numpy(), distance_upper_bound=1.0)
    ok = np.isfinite(d)
    du = a["u_px"].to_numpy()[ok] - b["u_px"].to_numpy()[j[ok]]
    dv = a["v_px"].to_numpy()[ok] - b["v_px"].to_numpy()[j[ok]]
    return float(np.sqrt(np.mean(du**2))), float(np.sqrt(np.mean(dv**2))), int(ok.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="auto")
    ap.add_argument("--images", type=int, default=0, help="first N images only (0 = all)")
    ap.add_argument("--every", type=int, default=4, help="smoothing-shift test on every K-th")
    ap.add_argument("--baseline", default=None, metavar="REV", help="git revision to compare")
    ap.add_argument("--baseline-params", default='{"code_family": "cern14"}', metavar="JSON")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"data not found at {DATA}")
    paths = sorted(DATA.glob("*.tif"))[: args.images or None]
    config = tomllib.loads(CONFIG.read_text()).get("extract", {})
    params = ExtractionParams(**{**config, "code_family": args.family})
    baseline = Baseline(args.baseline, json.loads(args.baseline_params)) if args.baseline else None
    ours_rows: list[dict] = []
    base_rows: list[dict] = []
    smooth = params.model_copy(update={"edge_smoothing_px": 1.0})
    rows, tables, families, shifts = [], [], [], []
    print(
        "| image | coded | uncoded | rejected (top 3) | uncoded rings | ms | blobs (cv2) | ms | targets ratio | time ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for k, path in enumerate(paths):
        image = read_image(path)
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if baseline is not None:
            base_rows.append(baseline.extract(path))
        c0 = time.thread_time()
        ex = extract_targets(image, params)
        ms = 1e3 * (time.thread_time() - c0)
        ours_rows.append(
            {
                "cpu_s": ms / 1e3,
                "targets": len(ex.targets),
                "codes": [int(c) for c in ex.targets["code_id"].dropna()],
                "sigma": ex.targets["sigma_px"].tolist(),
            }
        )
        n_blob, s_blob = _baseline(grey)
        t = ex.targets.assign(image_id=path.stem)
        tables.append(t)
        families.append(ex.family_codes or {})
        top = ", ".join(f"{r} {n}" for r, n in Counter(ex.rejected).most_common(3))
        rows.append((path.stem, ms, 1e3 * s_blob, ex.uncoded or {}))
        n_coded = int(t["code_id"].notna().sum())
        print(
            f"| {path.stem} | {n_coded} | {len(t) - n_coded} | {top} | "
            f"{json.dumps(ex.uncoded or {})} | {ms:.0f} | {n_blob} | {1e3 * s_blob:.0f} | "
            f"{len(t) / max(n_blob, 1):.2f} | {ms / max(1e3 * s_blob, 1e-3):.1f} |"
        )
        if args.every and k % args.every == 0:
            alt = extract_targets(image, smooth).targets
            for coded in (True, False):
                a = t[t["code_id"].notna() == coded]
                b = alt[alt["code_id"].notna() == coded] if coded else alt[alt["code_id"].isna()]
                shifts.append((coded, *_shift_rms(a, b)))
        sys.stdout.flush()
    ms_ours = np.array([r[1] for r in rows])
    ms_cv = np.array([r[2] for r in rows])
    print(
        f"\nCPU per image: ours median {np.median(ms_ours):.0f} ms (max {ms_ours.max():.0f}), "
        f"SimpleBlobDetector median {np.median(ms_cv):.0f} ms; ratio {np.median(ms_ours / ms_cv):.1f}"
    )
    choice = choose_family(families, params.code_family, len(paths))
    print("\n## code family\n")
    print(json.dumps(choice.as_dict()))
    obs = pd.concat(tables, ignore_index=True)
    if choice.family and families and families[0]:
        obs["code_id"] = pd.concat(
            [pd.Series(f[choice.family]) for f in families], ignore_index=True
        ).astype("Int64")
    dup_before = sum(r[3].get("duplicate in image", 0) for r in rows)
    cons = check_consistency(obs)
    res = cons.residual_px
    print("\n## code consistency\n")
    print(
        "| numbers | decodes | read twice in an image (rule) | twice after | pairs | residual px p50 / p95 / p99 | off plane | suspect |"
    )
    print("|---|---|---|---|---|---|---|---|")
    pct = np.percentile(res, [50, 95, 99]) if res.size else [np.nan] * 3
    print(
        f"| {cons.n_numbers} | {cons.n_observations} | {dup_before} | {len(cons.duplicates)} | "
        f"{cons.pairs} | {pct[0]:.2f} / {pct[1]:.2f} / {pct[2]:.2f} | "
        f"{list(cons.off_plane)} | {list(cons.suspect)} |"
    )
    per_number = obs[obs["code_id"].notna()].groupby("code_id")["image_id"].nunique()
    print(
        f"images per number: min {per_number.min()}, median {per_number.median():.0f}, max {per_number.max()}"
    )
    print(f"numbers: {sorted(int(c) for c in per_number.index)}")
    print("\n## centring precision (no reference)\n")
    print("| targets | sigma_px p10 / p50 / p90 | smoothing shift RMS u / v px | matched |")
    print("|---|---|---|---|")
    for coded in (True, False):
        sel = obs[obs["code_id"].notna() == coded]
        sp = np.percentile(sel["sigma_px"], [10, 50, 90]) if len(sel) else [np.nan] * 3
        sh = [s for s in shifts if s[0] == coded and s[3]]
        n = sum(s[3] for s in sh)
        su = np.sqrt(sum(s[1] ** 2 * s[3] for s in sh) / max(n, 1))
        sv = np.sqrt(sum(s[2] ** 2 * s[3] for s in sh) / max(n, 1))
        print(
            f"| {'coded' if coded else 'uncoded'} | {sp[0]:.3f} / {sp[1]:.3f} / {sp[2]:.3f} | "
            f"{su:.3f} / {sv:.3f} | {n} |"
        )
    if baseline is not None:
        baseline.close()
        _comparison(args.baseline, ours_rows, base_rows)


if __name__ == "__main__":
    main()
