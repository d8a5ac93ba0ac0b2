"""Is the real run's per-image residual field a centring bias of extraction (the flash's gradient)?

    .venv/bin/python bench/real_centring_bias.py --run RUN_ID   (IVMP_STORE: the store)

Per used observation of the run's final adjustment, from the stored grey image (the acquire
stage's copy) around the stored ellipse (centre u, v, semi-major a):

- the background's illumination gradient: a plane fitted (least squares, one 3-MAD clip) to
  the annulus 1.35 a - 1.85 a (inside a coded ring's inner radius 2 a), in DN per px;
- the dot's own brightness asymmetry: a plane fitted to the dot's interior (r < 0.6 a).

Why the predictors are not the raw gradients: the edge points are gradient maxima (Devernay,
`subpixel_edges`), which a constant added gradient does not move; what moves them is a
brightness that scales across the edge (a flash's hot spot lights dot and panel alike): with a
relative slope L'/L across an edge of blur sigma_b the gradient maximum shifts by about
sigma_b^2 L'/L, the same way on both sides of the dot. So each gradient g (DN/px) becomes a
displacement predictor p = g / level * w^2 (px), with w the stored edge width (px) and level the
contrast (background: the annulus' fitted level; dot: the dot's contrast). A positive slope
moves the centre toward the brighter side.

Printed: the regression of the residual vector (stored du, dv, px; the adjustment's, so the
part of a bias the adjustment absorbed is not in it) on each predictor and on all four jointly
(each predictor and its 90-degree rotation), per camera: slope, its sigma clustered by image
(neighbouring residuals correlate, an iid sigma would be too small), the fraction of residual
variance explained; the neighbouring residuals' correlation (30-120 px, residual / sigma) before
and after removing the fit; and, the fair test, the run's network re-adjusted with the joint
predictors as unknowns (per camera, `real_residual_field.adjust_with`): sigma0 and correlation
against the run's model re-adjusted without them.

The viewing-angle candidate (a real retro target has thickness and a retro lobe; the rendered
ones have neither), same table: the obliquity theta between the ray and the surface's normal,
p_tilt = a sin(theta) along the image direction the normal leans, p_centre = a sin(theta)
toward the principal point. And a second centring principle: the dot's grey-level centroid
above the annulus plane (area-based, blind to the edges), its difference from the ellipse
centre as a predictor and the whole network re-adjusted with the centroids as observations:
if the field is a centring artefact it changes with the principle; the cross term of the two
runs' residual fields (30-120 px neighbours) says how much of it they share. A coded target's
ring: the centroid of its sectors' light (annulus 1.5-3.3 a) as a predictor (0 for uncoded
dots), should the ring's asymmetry pull the centre. Per class of dot (coded, uncoded, small,
faint, on a steep gradient) RMS(residual / sigma). Last, the same target's residuals in the two images of one station (exposed together) against the next
station's. Nothing tuned: radii, predictors and the list were fixed before the first run.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from real_dot_surroundings import gradients, viewing  # noqa: E402
from real_field_regression import neighbour_correlation, regress  # noqa: E402
from real_network import stored_run_args  # noqa: E402
from real_residual_field import _field, adjust_with  # noqa: E402

from ivmp_core.photogrammetry.colmap_model import to_network  # noqa: E402
from ivmp_core.photogrammetry.network import INTRINSIC_NAMES, Network, residuals_px  # noqa: E402

PREDICTORS = ("background", "dot")
VIEWING = ("tilt", "centre")


def _design(g: pd.DataFrame, names: tuple[str, ...]) -> np.ndarray:
    """(n, 2, 2 len(names)) px: each predictor and its 90-degree rotation."""
    cols = []
    for name in names:
        pu, pv = g[f"p_{name}_u"].to_numpy(), g[f"p_{name}_v"].to_numpy()
        cols += [np.stack([pu, pv], 1), np.stack([-pv, pu], 1)]
    return np.nan_to_num(np.stack(cols, 2))


def _gradient_term(x_net: np.ndarray):
    """A `real_residual_field` term: the predictors' columns per camera as unknowns."""

    def term(net: Network, x: np.ndarray, y: np.ndarray):
        k = x_net.shape[2]
        cols = k * net.camera[:, None] + np.arange(k)
        return x_net, cols, 2 * k, np.zeros((0, 2 * k))

    return term


def _table(g: pd.DataFrame, rows: pd.DataFrame, sets: tuple[tuple[str, ...], ...]) -> None:
    r = rows[["du_px", "dv_px"]].to_numpy()
    uv = rows[["u_px", "v_px"]].to_numpy()
    sig = rows["sigma_px"].to_numpy()
    image = pd.factorize(rows["image_id"])[0]
    print(
        "\n| predictor | camera | n | slope along (sigma, clustered) | slope across (sigma) | "
        "variance explained | corr. before | corr. after |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for names in sets:
        x = _design(g, names)
        for cam in ("main", "assistant", "both"):
            sel = np.ones(len(r), bool) if cam == "both" else (rows["camera"] == cam).to_numpy()
            fit = regress(r[sel], x[sel], image[sel])
            w0 = r[sel] / sig[sel, None]
            w1 = (r[sel] - fit["fit"]) / sig[sel, None]
            c0 = neighbour_correlation(image[sel], uv[sel], w0)
            c1 = neighbour_correlation(image[sel], uv[sel], w1)
            b, s = fit["beta"], fit["sigma"]
            along = ", ".join(f"{b[2 * i]:+.3g} ({s[2 * i]:.2g})" for i in range(len(names)))
            across = ", ".join(
                f"{b[2 * i + 1]:+.3g} ({s[2 * i + 1]:.2g})" for i in range(len(names))
            )
            print(
                f"| {' + '.join(names)} | {cam} | {sel.sum()} | {along} | {across} | "
                f"{100 * fit['explained']:.1f} % | {c0:.2f} | {c1:.2f} |",
                flush=True,
            )


def _quantiles(rows: pd.DataFrame, g: pd.DataFrame) -> None:
    r = rows[["du_px", "dv_px"]].to_numpy()
    print("| quantity | median | 90 % | max |\n|---|---|---|---|")
    for lab, q in (
        ("background gradient DN/px", np.hypot(g["bg_gu"], g["bg_gv"])),
        ("dot interior gradient DN/px", np.hypot(g["dot_gu"], g["dot_gv"])),
        ("|p background| px", np.hypot(g["p_background_u"], g["p_background_v"])),
        ("|p dot| px", np.hypot(g["p_dot_u"], g["p_dot_v"])),
        ("obliquity theta deg", g["theta_deg"]),
        ("|p tilt| px", np.hypot(g["p_tilt_u"], g["p_tilt_v"])),
        ("|residual| px", np.hypot(r[:, 0], r[:, 1])),
    ):
        q = np.asarray(q, dtype=float)
        print(
            f"| {lab} | {np.nanmedian(q):.3f} | {np.nanpercentile(q, 90):.3f} | "
            f"{np.nanmax(q):.3f} |"
        )


def station_pairs(rows: pd.DataFrame, station: np.ndarray, target: np.ndarray) -> None:
    """Do the two images exposed together share their field? The same target's residual
    (residual / sigma) in the main and the assistant image of one station, their correlation,
    against the same pairs with the assistant taken from another station."""
    w = rows[["du_px", "dv_px"]].to_numpy() / rows[["sigma_px"]].to_numpy()
    df = pd.DataFrame({"s": station, "t": target, "cam": rows["camera"].to_numpy()})
    df[["wu", "wv"]] = w
    m = df[df["cam"] == "main"].set_index(["s", "t"])
    a = df[df["cam"] == "assistant"].set_index(["s", "t"])
    both = m.merge(a, left_index=True, right_index=True, suffixes=("_m", "_a"))

    def corr(x: pd.DataFrame) -> tuple[float, float]:
        return tuple(float(np.corrcoef(x[f"w{ax}_m"], x[f"w{ax}_a"])[0, 1]) for ax in ("u", "v"))

    same = corr(both)
    shifted = both.reset_index()
    st = np.sort(shifted["s"].unique())
    nxt = dict(zip(st, np.roll(st, 1), strict=True))
    other = a.rename(index=nxt, level=0)
    moved = m.merge(other, left_index=True, right_index=True, suffixes=("_m", "_a"))
    print(
        f"\nmain vs assistant, same target: same station corr u / v {same[0]:.2f} / "
        f"{same[1]:.2f} ({len(both)} pairs); assistant of the next station "
        f"{corr(moved)[0]:.2f} / {corr(moved)[1]:.2f} ({len(moved)} pairs)"
    )


def classes(rows: pd.DataFrame, g: pd.DataFrame) -> None:
    """RMS(residual / sigma) and the neighbour correlation per class of observation: is the
    noise model wrong for some kind of dot (hot-spot donuts, saturated, coded, small, faint)?"""
    w = rows[["du_px", "dv_px"]].to_numpy() / rows[["sigma_px"]].to_numpy()
    a = rows["semi_major_px"].to_numpy()
    c = rows["contrast"].to_numpy()
    gd = np.hypot(g["dot_gu"], g["dot_gv"]).to_numpy()
    sets = {
        "all": np.ones(len(rows), bool),
        "coded (ring)": rows["has_ring"].to_numpy(bool),
        "uncoded": ~rows["has_ring"].to_numpy(bool),
        "donut (hot spot)": rows["is_donut"].to_numpy(bool),
        "saturated": rows["saturated"].to_numpy(bool),
        "semi-major below its median": a < np.median(a),
        "semi-major above its median": a >= np.median(a),
        "contrast below its median": c < np.median(c),
        "contrast above its median": c >= np.median(c),
        "dot gradient in its top 10 %": gd >= np.nanpercentile(gd, 90),
    }
    print(
        "\n| class | n | RMS(res/sigma) u / v | median sigma px | RMS residual px | "
        "neighbour covariance 1e-4 px^2 |"
    )
    print("|---|---|---|---|---|---|")
    image = pd.factorize(rows["image_id"])[0]
    uv = rows[["u_px", "v_px"]].to_numpy()
    r = rows[["du_px", "dv_px"]].to_numpy()
    for label, sel in sets.items():
        if not sel.any():
            print(f"| {label} | 0 | | | | |")
            continue
        q = np.sqrt(np.mean(w[sel] ** 2, 0))
        print(
            f"| {label} | {sel.sum()} | {q[0]:.2f} / {q[1]:.2f} | "
            f"{np.median(rows['sigma_px'].to_numpy()[sel]):.4f} | "
            f"{np.sqrt(np.mean(r[sel] ** 2)):.4f} | "
            f"{1e4 * neighbour_correlation(image[sel], uv[sel], r[sel], normalise=False):.2f} |"
        )


def main() -> None:
    args, dirs, model, rig = stored_run_args(__doc__, steps=8)
    base, labels, _ = to_network(model, rig, (INTRINSIC_NAMES, INTRINSIC_NAMES), True, True)
    # Everything in the network's observation order.
    order = model.obs["obs_index"].to_numpy()
    res = pd.read_parquet(dirs["adjust"] / "residuals.parquet").set_index("obs_index")
    obs = pd.read_parquet(dirs["extract"] / "observations.parquet")
    rows = obs.iloc[order].copy()
    rows.index = pd.RangeIndex(len(rows))
    rows[["du_px", "dv_px"]] = res.loc[order, ["du_px", "dv_px"]].to_numpy()
    images = pd.read_parquet(dirs["acquire"] / "images.parquet").set_index("image_id")
    rows["camera"] = images.loc[rows["image_id"], "camera"].to_numpy()
    g = gradients(dirs, rows)
    points = pd.read_parquet(dirs["adjust"] / "points3d.parquet").set_index("target_id")
    on_surface = points.loc[[str(t) for t in labels], "on_surface"].to_numpy(dtype=bool)
    view = viewing(base, on_surface)
    a = rows["semi_major_px"].to_numpy()
    g["theta_deg"] = view["theta_deg"].to_numpy()
    g["p_centroid_u"], g["p_centroid_v"] = g["cen_du"], g["cen_dv"]
    g["p_ring_u"], g["p_ring_v"] = g["ring_du"], g["ring_dv"]
    for name in ("tilt", "pp"):
        for ax in ("u", "v"):
            g[f"p_{'centre' if name == 'pp' else name}_{ax}"] = (
                a * view["sin"].to_numpy() * view[f"{name}_{ax}"].to_numpy()
            )
    print(f"run {args.run}: {len(rows)} used observations in {rows['image_id'].nunique()} images")
    _quantiles(rows, g)
    classes(rows, g)
    _table(
        g,
        rows,
        (
            ("background",),
            ("dot",),
            ("background_raw",),
            ("dot_raw",),
            PREDICTORS,
            ("tilt",),
            ("centre",),
            VIEWING,
            ("centroid",),
            ("ring",),
        ),
    )
    cen = np.nan_to_num(g[["cen_du", "cen_dv"]].to_numpy())
    sig = rows["sigma_px"].to_numpy()
    image = pd.factorize(rows["image_id"])[0]
    print(
        f"centroid - ellipse centre: RMS u / v {np.sqrt(np.mean(cen**2, 0)).round(4).tolist()} px, "
        f"its own neighbour corr. {neighbour_correlation(image, rows[['u_px', 'v_px']].to_numpy(), cen / sig[:, None]):.2f}"
    )
    station = images.loc[rows["image_id"], "station_id"].to_numpy()
    station_pairs(rows, station, rows.index.map(lambda i: labels[base.point[i]]).to_numpy())
    # The fair test: the predictors as unknowns of the adjustment itself.
    fixed = int(np.argmax(np.bincount(base.frame)))
    errors = {}
    print(
        "\n| re-adjusted network | extra parameters | sigma0 | RMS du / dv px | "
        "neighbour corr. 30-120 px | neighbour covariance 1e-4 px^2 |"
    )
    print("|---|---|---|---|---|---|")
    for label, names in (
        ("run's model", None),
        ("+ gradient predictors (background, dot) per camera", PREDICTORS),
        ("+ viewing predictors (tilt, centre) per camera", VIEWING),
        ("run's model, centres = grey-level centroids", "centroid"),
    ):
        term = None if names in (None, "centroid") else _gradient_term(_design(g, names))
        net = replace(
            base,
            uv=base.uv + cen if names == "centroid" else base.uv,
            R=base.R.copy(),
            t=base.t.copy(),
            X=base.X.copy(),
            intrinsics=base.intrinsics.copy(),
            assistant_from_main=base.assistant_from_main.copy(),
        )
        fit = adjust_with(net, fixed, term, args.steps)
        e = residuals_px(net) - _field(net, term, fit["theta"])
        cov = neighbour_correlation(image, net.uv, e, normalise=False)
        errors[names] = e
        print(
            f"| {label} | {fit['extra']} | {fit['sigma0']:.3f} | {fit['rms_uv'][0]:.4f} / "
            f"{fit['rms_uv'][1]:.4f} | {fit['corr']:.2f} | {1e4 * cov:.2f} |",
            flush=True,
        )
        if term is not None and names != "centroid":
            print(f"  coefficients (main, then assistant): {np.round(fit['theta'], 3).tolist()}")
    cross = neighbour_correlation(
        image, rows[["u_px", "v_px"]].to_numpy(), errors[None], other=errors["centroid"]
    )
    print(
        "the ellipse run's residual at one target . the centroid run's at its neighbours "
        f"(30-120 px): {1e4 * cross:.2f} 1e-4 px^2 (the same field if it equals both "
        "covariances, none if 0)"
    )
    summary = json.loads((dirs["adjust"] / "adjust_summary.json").read_text())
    print(f"the run's own sigma0 {summary['sigma0']:.3f}")


if __name__ == "__main__":
    main()
