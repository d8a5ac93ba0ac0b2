"""Target extraction benchmark: accuracy against truth, real images, speed against OpenCV.

    .venv/bin/python bench/extract.py [--stations 4] [--out /tmp/ivmp_extract_bench]

Prints five tables:

1. rendered full-resolution views (`ivmp_core.simulation.render`, default noise and blur, both cameras
   at a few planned stations): targets found, centre RMSE against the exact ellipse centres
   and against the projected 3-D centres (raw, then after `correct_centre_bias` with the true
   normals), sigma consistency, coded IDs right / wrong; the same for the plain OpenCV
   baseline (Otsu threshold + connected components + `cv2.fitEllipse` on the contour);
2. analytic dense scenes over noise and blur (tests/ivmp_core/targets/target_scenes.py);
3. real images: the TU Dresden coded sheets and the DICe dot plates (annotated PNGs go to
   ``--out``);
4. speed on one 6576 x 4384 frame, one core: ours vs the baseline, CPU ms and ratio;
5. false targets: dim printed dots on paper-like texture, which must not be trusted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "ivmp_core" / "targets"))

from ivmp_core.geometry.camera_model import default_rig  # noqa: E402
from ivmp_core.geometry.kinematics import PlatformMount  # noqa: E402
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose  # noqa: E402
from ivmp_core.simulation.imaging import RenderParams  # noqa: E402
from ivmp_core.simulation.render import render_rig  # noqa: E402
from ivmp_core.simulation.scene import SceneParams, build_scene  # noqa: E402
from ivmp_core.targets.centre_bias import correct_centre_bias  # noqa: E402
from ivmp_core.targets.detection import ExtractionParams, detect_targets  # noqa: E402
from ivmp_core.targets.grey_image import grey_for_extraction  # noqa: E402
from tasks.sources.image_files import read_image  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def baseline_targets(image: np.ndarray) -> pd.DataFrame:
    """Plain OpenCV: Otsu threshold (light targets), components, fitEllipse on each contour."""
    img8 = (
        image
        if image.dtype == np.uint8
        else cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    )
    _, binary = cv2.threshold(img8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    rows = []
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if area < 20 or w > 200 or h > 200:
            continue
        roi = (labels[y : y + h, x : x + w] == i).astype(np.uint8)
        contours, _ = cv2.findContours(roi, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        c = max(contours, key=len)
        if len(c) < 6:
            continue
        (cu, cv_), (a, b), _ = cv2.fitEllipse(c)
        if min(a, b) <= 0 or max(a, b) / min(a, b) > 3:
            continue
        rows.append((cu + x, cv_ + y))
    return pd.DataFrame(rows, columns=["u_px", "v_px"])


def cpu_time(f, repeat: int = 3):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        out = f()
        best = min(best, time.process_time() - t0)
    return best, out


def match(found: pd.DataFrame, truth_uv: np.ndarray, tol_px: float = 2.0, name: str = "u"):
    """Nearest ``found`` row (columns ``{name}_px, v..``) within tol of each truth point."""
    cols = ["u_px", "v_px"] if name == "u" else ["ue_px", "ve_px"]
    if len(found) == 0 or len(truth_uv) == 0:
        return np.zeros(len(truth_uv), bool), np.zeros(len(truth_uv), int)
    d, idx = cKDTree(found[cols].to_numpy()).query(truth_uv)
    return d < tol_px, idx


def rendered_views(n_stations: int):
    scene = build_scene(SceneParams())
    rig = default_rig("full")
    plan = plan_stations(scene, rig, PlanParams())
    params = ExtractionParams(code_bits=scene.n_bits)
    stations = np.linspace(0, len(plan.stations) - 1, n_stations).astype(int)
    views = []
    for st in stations:
        r = plan.stations.iloc[st]
        pose = planned_pose(r, PlatformMount())
        for cam, res in render_rig(scene, rig, pose, RenderParams(), seed=int(st)).items():
            views.append((f"station {st} {cam}", res, rig.intrinsics(cam)))
    return scene, params, views


def score_rendered(scene, params, views) -> None:
    # Fully visible: inside the frame and at least min_diameter_px (the detector's declared
    # floor) across the minor axis; also shown for the comfortable >= 6 px population.
    detections = [detect_targets(res.image, params) for _, res, _ in views]
    for min_px in (6.0, params.min_diameter_px):
        score_population(scene, params, views, detections, min_px)
    print_size_bins(views, detections)


def score_population(scene, params, views, detections, min_px: float) -> None:
    rows = {"ours": [], "baseline": []}
    cpu = {"ours": [], "baseline": []}
    order = np.argsort(scene.target_id)
    for (_, res, camera), ours in zip(views, detections, strict=True):
        everything = res.truth[res.truth.in_image].reset_index(drop=True)
        truth = everything[2 * everything.minor_px >= min_px].reset_index(drop=True)
        t_ours, _ = cpu_time(lambda res=res: detect_targets(res.image, params), 1)
        t_base, base = cpu_time(lambda res=res: baseline_targets(res.image), 1)
        cpu["ours"].append(t_ours)
        cpu["baseline"].append(t_base)
        idx = order[np.searchsorted(scene.target_id, truth.target_id.to_numpy(), sorter=order)]
        r, t = res.cam_from_world[:3, :3], res.cam_from_world[:3, 3]
        centres_cam = scene.centre_mm[idx] @ r.T + t
        normals_cam = scene.normal[idx] @ r.T
        for name, found in (("ours", ours), ("baseline", base)):
            ok, j = match(found, truth[["ue_px", "ve_px"]].to_numpy())
            det = found.iloc[j[ok]]
            uv = det[["u_px", "v_px"]].to_numpy()
            row = {
                "n": len(truth),
                "found": int(ok.sum()),
                "extra": int(
                    (~match(res.truth, found[["u_px", "v_px"]].to_numpy(), name="ue")[0]).sum()
                ),
                "err_e": uv - truth[["ue_px", "ve_px"]].to_numpy()[ok],
                "err_p": uv - truth[["u_px", "v_px"]].to_numpy()[ok],
            }
            if name == "ours":
                corrected = correct_centre_bias(
                    uv, camera.matrix, centres_cam[ok], normals_cam[ok], scene.radius_mm[idx][ok]
                )
                row["err_c"] = corrected - truth[["u_px", "v_px"]].to_numpy()[ok]
                row["sigma"] = det.sigma_px.to_numpy()
                got = det.code_id.to_numpy(dtype=float, na_value=0)
                want = truth.code_id.to_numpy(dtype=float, na_value=0)[ok]
                row["coded"] = int((want > 0).sum())
                row["right"] = int(((got == want) & (want > 0)).sum())
                row["wrong"] = int(((got > 0) & (got != want)).sum())
            rows[name].append(row)

    def rms(key, name):
        e = np.concatenate([r[key] for r in rows[name]])
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    print(
        f"\n1. Rendered full-resolution views ({len(views)} images, default RenderParams), "
        f"targets >= {min_px:g} px across the minor axis"
    )
    print(
        f"{'method':9s} {'found':>11s} {'extra':>5s} {'rmse_ellipse':>12s} {'rmse_proj':>9s} "
        f"{'rmse_proj_corr':>14s} {'sigma_ratio':>11s} {'ids ok/coded':>12s} {'wrong':>5s} "
        f"{'cpu_ms/img':>10s}"
    )
    for name in ("ours", "baseline"):
        n = sum(r["n"] for r in rows[name])
        f = sum(r["found"] for r in rows[name])
        extra = sum(r["extra"] for r in rows[name])
        ms = 1000 * np.mean(cpu[name])
        if name == "ours":
            e = np.concatenate([r["err_e"] for r in rows[name]])
            s = np.concatenate([r["sigma"] for r in rows[name]])
            ratio = float(np.sqrt(np.mean(e**2 / s[:, None] ** 2)))
            ok = sum(r["right"] for r in rows[name])
            coded = sum(r["coded"] for r in rows[name])
            wrong = sum(r["wrong"] for r in rows[name])
            print(
                f"{name:9s} {f:5d}/{n:<5d} {extra:5d} {rms('err_e', name):12.4f} "
                f"{rms('err_p', name):9.4f} {rms('err_c', name):14.4f} {ratio:11.2f} "
                f"{ok:5d}/{coded:<6d} {wrong:5d} {ms:10.0f}"
            )
        else:
            print(
                f"{name:9s} {f:5d}/{n:<5d} {extra:5d} {rms('err_e', name):12.4f} "
                f"{rms('err_p', name):9.4f} {'-':>14s} {'-':>11s} {'-':>12s} {'-':>5s} "
                f"{ms:10.0f}"
            )
    print("   targets inside the frame; rmse per axis, px; sigma_ratio = RMS(error / sigma) per")
    print("   axis (1 = honest); rmse_proj_corr: ellipse centres corrected with the true normals")
    print("   (centre_bias); extra = detections more than 2 px from every rendered target")
    print("   (baseline: panel texture, code-ring segments).")


def print_size_bins(views, detections) -> None:
    bins = [0, 4, 5, 6, 8, 12, 1000]
    index = pd.IntervalIndex.from_breaks(bins)
    found = pd.Series(0, index=index)
    total = pd.Series(0, index=index)
    err2 = pd.Series(0.0, index=index)
    for (_, res, _), det in zip(views, detections, strict=True):
        everything = res.truth[res.truth.in_image].reset_index(drop=True)
        uv = everything[["ue_px", "ve_px"]].to_numpy()
        hit, j = match(det, uv)
        size_bin = pd.cut(2 * everything.minor_px, bins)
        total += size_bin.value_counts().reindex(index, fill_value=0)
        found += size_bin[hit].value_counts().reindex(index, fill_value=0)
        e2 = ((det[["u_px", "v_px"]].to_numpy()[j[hit]] - uv[hit]) ** 2).mean(axis=1)
        per_bin = pd.Series(e2).groupby(size_bin[hit].to_numpy(), observed=False).sum()
        err2 = err2.add(per_bin.reindex(index, fill_value=0.0), fill_value=0.0)
    print("   ours by minor-axis diameter (px), all targets inside the frame:")
    print(f"     {'bin':12s} {'found':>11s} {'rmse_px':>8s}")
    for interval in index:
        rmse = np.sqrt(err2[interval] / found[interval]) if found[interval] else float("nan")
        print(
            f"     {str(interval):12s} {int(found[interval]):5d}/{int(total[interval]):<5d} {rmse:8.4f}"
        )


def analytic_scenes() -> None:
    from target_scenes import panel_targets, render_scene

    print("\n2. Analytic scenes, 1600 x 1200 px, 45 deg tilt, 10-20 mm targets (2 seeds each)")
    print(
        f"{'noise':>5s} {'blur':>5s} {'found':>9s} {'rmse':>7s} {'rms_sigma':>9s} "
        f"{'sigma_ratio':>11s} {'wrong_ids':>9s}"
    )
    for noise in (0.5, 2.0, 5.0):
        for blur in (0.5, 0.8, 1.2):
            errs, sig, n, f, wrong = [], [], 0, 0, 0
            for seed in range(2):
                targets = panel_targets(1600, 1200, seed=seed)
                img, truth = render_scene(
                    1600, 1200, targets, seed=seed, noise_sigma=noise, blur_sigma_px=blur
                )
                df = detect_targets(img)
                ok, j = match(df, truth["uv_px"])
                ok &= truth["detectable"]
                det = df.iloc[j[ok]]
                errs.append(det[["u_px", "v_px"]].to_numpy() - truth["ellipse_uv_px"][ok])
                sig.append(det.sigma_px.to_numpy())
                n += int(truth["detectable"].sum())
                f += int(ok.sum())
                got = det.code_id.to_numpy(dtype=float, na_value=0)
                wrong += int(((got > 0) & (got != truth["code_id"][ok])).sum())
            e, s = np.concatenate(errs), np.concatenate(sig)
            print(
                f"{noise:5.1f} {blur:5.1f} {f:4d}/{n:<4d} {np.sqrt(np.mean(e**2)):7.4f} "
                f"{np.sqrt(np.mean(s**2)):9.4f} {np.sqrt(np.mean(e**2 / s[:, None] ** 2)):11.2f} "
                f"{wrong:9d}"
            )


def annotate(image: np.ndarray, df: pd.DataFrame, path: Path) -> None:
    vis = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    for r in df.itertuples():
        coded = pd.notna(r.code_id)
        colour = (0, 0, 255) if coded else (255, 0, 255) if r.is_donut else (0, 200, 0)
        box = ((r.u_px, r.v_px), (2 * r.semi_major_px, 2 * r.semi_minor_px), r.angle_deg)
        cv2.ellipse(vis, box, colour, 1)
        if coded:
            cv2.putText(
                vis,
                str(int(r.code_id)),
                (int(r.u_px + r.semi_major_px + 2), int(r.v_px)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                colour,
                1,
            )
    cv2.imwrite(str(path), vis)


def real_images(out: Path) -> None:
    print("\n3. Real images")
    if not DATA.is_dir():
        print(f"   skipped: {DATA} not found")
        return
    out.mkdir(parents=True, exist_ok=True)
    sheet = DATA / "coded_targets_tu_dresden"
    expected = {1, 3, 24, 43, 44, 49, 50, 70, 71, 91, 106, 107}
    print("   default ExtractionParams; colour JPEGs as they are (luma)")
    for name in ("in.jpg", "test_data_example.jpg"):
        colour = read_image(sheet / name)
        t, df = cpu_time(lambda img=colour: detect_targets(img), 1)
        ids = sorted(int(c) for c in df.code_id.dropna())
        img, how = grey_for_extraction(colour)
        annotate(img, df, out / f"{Path(name).stem}_annotated.png")
        print(f"   {name} ({how}): {len(df)} targets, {len(ids)} coded, {1000 * t:.0f} ms")
        if name == "in.jpg":
            print(
                f"      IDs {ids}; expected (out.jpg) {sorted(expected)}; "
                f"missing {sorted(expected - set(ids))}, not in out.jpg {sorted(set(ids) - expected)}"
            )
        else:
            print(f"      IDs {ids}")
    dots = DATA / "stereo_dots_dice"
    reference = {"0001": (80, 80), "0002": (80, 80), "0003": (81, 87)}
    for pair, want in reference.items():
        for cam in (0, 1):
            path = dots / f"CalB-sys2-{pair}_{cam}.jpeg"
            img = read_image(path)
            df = detect_targets(img)
            annotate(img, df, out / f"{path.stem}_annotated.png")
            print(
                f"   dice {path.name}: {len(df)} dots (adaptive-threshold reference {want[cam]}), "
                f"{int(df.is_donut.sum())} donuts flagged, median sigma {df.sigma_px.median():.3f} px"
            )
    print(f"   annotated images in {out}")


def texture_false_targets(seeds: int = 12) -> None:
    """Dim printed dots (14 of 255 levels) on paper-like texture: none may be trusted."""
    from target_scenes import panel_targets, paper_texture, render_scene

    total = ours = base = 0
    for seed in range(seeds):
        targets = panel_targets(1200, 900, radius_mm=(2.6, 3.4), coded_fraction=0.0, seed=seed)
        img, _ = render_scene(
            1200, 900, targets, background=20, foreground=34, noise_sigma=0.3, seed=seed
        )
        textured = np.clip(img + paper_texture(img.shape, seed + 100), 0, 255).astype(np.uint8)
        total += len(targets)
        ours += len(detect_targets(textured))
        base += len(baseline_targets(textured))
    print(f"\n5. Dim dots on paper texture ({seeds} images, contrast 14, texture sigma 3 levels)")
    print(f"   {total} dots; reported by ours {ours} (should be 0), by the baseline {base}")


def speed(views) -> None:
    print("\n4. Speed, one 6576 x 4384 frame, one core (best of 3, CPU time)")
    cv2.setNumThreads(1)
    name, res, _ = max(views, key=lambda v: len(v[1].truth))
    params = ExtractionParams(code_bits=12)
    t_ours, df = cpu_time(lambda: detect_targets(res.image, params))
    t_base, base = cpu_time(lambda: baseline_targets(res.image))
    print(
        f"   {name}: {len(res.truth)} targets in view; ours {1000 * t_ours:.0f} ms "
        f"({len(df)} found), baseline {1000 * t_base:.0f} ms ({len(base)} blobs), "
        f"ratio ours / baseline {t_ours / t_base:.2f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stations", type=int, default=4)
    ap.add_argument("--out", type=Path, default=Path("/tmp/ivmp_extract_bench"))
    ap.add_argument("--skip-analytic", action="store_true")
    args = ap.parse_args()
    scene, params, views = rendered_views(args.stations)
    score_rendered(scene, params, views)
    if not args.skip_analytic:
        analytic_scenes()
    real_images(args.out)
    speed(views)
    texture_false_targets()


if __name__ == "__main__":
    main()
