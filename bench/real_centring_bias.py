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
runs' residual fields (30-120 px neighbours) says how much of it they share. Last, the same
target's residuals in the two images of one station (exposed together) against the next
station's. Nothing tuned: radii, predictors and the list were fixed before the first run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from real_network import _adjusted_model, stage_dirs  # noqa: E402
from real_residual_field import _field, adjust_with  # noqa: E402

from ivmp_core.photogrammetry.colmap_model import to_network  # noqa: E402
from ivmp_core.photogrammetry.network import (  # noqa: E402
    INTRINSIC_NAMES,
    Network,
    camera_points,
    residuals_px,
)

PREDICTORS = ("background", "dot")
VIEWING = ("tilt", "centre")


def _plane(img: np.ndarray, u: float, v: float, r_lo: float, r_hi: float) -> tuple[float, ...]:
    """(level DN, gu, gv DN/px, n pixels) of a plane fitted to pixels r_lo <= r < r_hi."""
    h, w = img.shape
    x0, x1 = max(int(u - r_hi) - 1, 0), min(int(u + r_hi) + 2, w)
    y0, y1 = max(int(v - r_hi) - 1, 0), min(int(v + r_hi) + 2, h)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    dx, dy = xx - u, yy - v
    r = np.hypot(dx, dy)
    sel = (r >= r_lo) & (r < r_hi)
    if sel.sum() < 8:
        return (np.nan, np.nan, np.nan, 0)
    z = img[y0:y1, x0:x1][sel].astype(np.float64)
    a = np.stack([np.ones(sel.sum()), dx[sel], dy[sel]], 1)
    keep = np.ones(len(z), dtype=bool)
    for _ in range(2):
        coef = np.linalg.lstsq(a[keep], z[keep], rcond=None)[0]
        e = z - a @ coef
        mad = 1.4826 * np.median(np.abs(e[keep] - np.median(e[keep])))
        keep = np.abs(e) <= 3 * max(mad, 0.5)
    return (float(coef[0]), float(coef[1]), float(coef[2]), int(keep.sum()))


def centroid_offset(
    img: np.ndarray, u: float, v: float, r_hi: float, plane: tuple[float, ...]
) -> tuple[float, float]:
    """(du, dv) px of the dot's grey-level centroid (above the background ``plane``, within
    r_hi of (u, v)) from (u, v): an area-based centre, blind to where the edges are."""
    h, w = img.shape
    x0, x1 = max(int(u - r_hi) - 1, 0), min(int(u + r_hi) + 2, w)
    y0, y1 = max(int(v - r_hi) - 1, 0), min(int(v + r_hi) + 2, h)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    dx, dy = xx - u, yy - v
    bg = plane[0] + plane[1] * dx + plane[2] * dy
    wgt = np.clip(img[y0:y1, x0:x1] - bg, 0.0, None) * (np.hypot(dx, dy) < r_hi)
    tot = wgt.sum()
    if not np.isfinite(tot) or tot <= 0:
        return (np.nan, np.nan)
    return (float((wgt * dx).sum() / tot), float((wgt * dy).sum() / tot))


def gradients(dirs: dict[str, Path], rows: pd.DataFrame) -> pd.DataFrame:
    """Per row of ``rows`` (observations joined to residuals): the two planes and predictors."""
    images = pd.read_parquet(dirs["acquire"] / "images.parquet").set_index("image_id")
    out = []
    for image_id, grp in rows.groupby("image_id", sort=False):
        img = cv2.imread(str(dirs["acquire"] / images.loc[image_id, "path"]), cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        for idx, o in grp.iterrows():
            a = float(o["semi_major_px"])
            bg = _plane(img, o["u_px"], o["v_px"], 1.35 * a, 1.85 * a)
            dot = _plane(img, o["u_px"], o["v_px"], 0.0, 0.6 * a)
            cen = centroid_offset(img, o["u_px"], o["v_px"], 1.3 * a, bg)
            out.append((idx, *bg[:3], *dot[1:3], *cen))
        print(f"  gradients: {image_id}", file=sys.stderr, flush=True)
    g = pd.DataFrame(
        out, columns=["idx", "bg_level", "bg_gu", "bg_gv", "dot_gu", "dot_gv", "cen_du", "cen_dv"]
    )
    g = g.set_index("idx").reindex(rows.index)
    w2 = rows["edge_width_px"].to_numpy() ** 2
    bg_level = np.maximum(g["bg_level"].to_numpy(), 1.0)
    contrast = np.maximum(rows["contrast"].to_numpy(), 1.0)
    g["p_background_u"] = g["bg_gu"] / bg_level * w2
    g["p_background_v"] = g["bg_gv"] / bg_level * w2
    g["p_dot_u"] = g["dot_gu"] / contrast * w2
    g["p_dot_v"] = g["dot_gv"] / contrast * w2
    # The raw gradients too (DN/px), should the scaling above be the wrong physics.
    for name, pre in (("background_raw", "bg"), ("dot_raw", "dot")):
        g[f"p_{name}_u"], g[f"p_{name}_v"] = g[f"{pre}_gu"], g[f"{pre}_gv"]
    return g


def viewing(net: Network, on_surface: np.ndarray) -> pd.DataFrame:
    """Per network observation: the target's obliquity and two direction predictors (px).

    The targets' normal is the plane through the surface targets (``on_surface`` per network
    point), turned toward the cameras; the raised fixture's targets take it too. theta: the
    angle between the viewing ray and that normal. ``p_tilt``: a sin(theta) times the image
    direction in which the normal leans (a thick target's wall, a retro lobe off the axis: the
    stored semi-major a stands for the target's px per mm); ``p_centre``: a sin(theta) times
    the unit vector toward the principal point.
    """
    x = net.X[on_surface]
    c = x.mean(0)
    normal = np.linalg.svd(x - c)[2][2]
    _, pc, sensor = camera_points(net)
    nc = np.einsum("nij,nj->ni", sensor, np.einsum("nij,j->ni", net.R[net.frame], normal))
    d = pc / np.linalg.norm(pc, axis=1, keepdims=True)
    if np.median((nc * d).sum(1)) > 0:
        nc = -nc
    cos = np.clip(-(nc * d).sum(1), -1.0, 1.0)
    sin = np.sqrt(1.0 - cos**2)
    k = net.intrinsics[net.camera]
    tip = pc + nc
    img = np.stack(
        [
            k[:, 0] * (tip[:, 0] / tip[:, 2] - pc[:, 0] / pc[:, 2]),
            k[:, 1] * (tip[:, 1] / tip[:, 2] - pc[:, 1] / pc[:, 2]),
        ],
        1,
    )
    img /= np.maximum(np.linalg.norm(img, axis=1, keepdims=True), 1e-12)
    to_pp = k[:, 2:4] - net.uv
    to_pp /= np.maximum(np.linalg.norm(to_pp, axis=1, keepdims=True), 1e-12)
    return pd.DataFrame(
        {
            "theta_deg": np.degrees(np.arccos(cos)),
            "sin": sin,
            "tilt_u": img[:, 0],
            "tilt_v": img[:, 1],
            "pp_u": to_pp[:, 0],
            "pp_v": to_pp[:, 1],
        }
    )


def _design(g: pd.DataFrame, names: tuple[str, ...]) -> np.ndarray:
    """(n, 2, 2 len(names)) px: each predictor and its 90-degree rotation."""
    cols = []
    for name in names:
        pu, pv = g[f"p_{name}_u"].to_numpy(), g[f"p_{name}_v"].to_numpy()
        cols += [np.stack([pu, pv], 1), np.stack([-pv, pu], 1)]
    return np.nan_to_num(np.stack(cols, 2))


def regress(r: np.ndarray, x: np.ndarray, cluster: np.ndarray) -> dict:
    """Least squares r (n, 2) = x (n, 2, k) beta; sigma of beta clustered by ``cluster``."""
    a = np.concatenate([x[:, 0, :], x[:, 1, :]], 0)
    b = np.concatenate([r[:, 0], r[:, 1]])
    cl = np.concatenate([cluster, cluster])
    nm = a.T @ a
    beta = np.linalg.solve(nm, a.T @ b)
    e = b - a @ beta
    inv = np.linalg.inv(nm)
    meat = np.zeros_like(nm)
    for c in np.unique(cl):
        s = a[cl == c].T @ e[cl == c]
        meat += np.outer(s, s)
    cov = inv @ meat @ inv
    fit = (a @ beta).reshape(2, -1).T
    return {
        "beta": beta,
        "sigma": np.sqrt(np.diag(cov)),
        "explained": 1.0 - float((e**2).sum() / (b**2).sum()),
        "fit": fit,
    }


def neighbour_correlation(
    image: np.ndarray,
    uv: np.ndarray,
    w: np.ndarray,
    lo: float = 30.0,
    hi: float = 120.0,
    normalise: bool = True,
    other: np.ndarray | None = None,
) -> float:
    """Mean over same-image pairs ``lo``-``hi`` px apart of w_i . w_j, over the mean |w|^2
    (``normalise``; else the mean itself: the field's covariance in w's units squared). With
    ``other`` (n, 2): the cross term (w_i . other_j + other_i . w_j) / 2 instead, unnormalised."""
    o = w if other is None else other
    num, cnt = 0.0, 0
    for i in np.unique(image):
        sel = np.flatnonzero(image == i)
        d = np.linalg.norm(uv[sel, None] - uv[None, sel], axis=2)
        a, b = np.nonzero(np.triu((d >= lo) & (d <= hi), 1))
        num += 0.5 * float((w[sel][a] * o[sel][b] + o[sel][a] * w[sel][b]).sum())
        cnt += len(a)
    cov = num / max(cnt, 1)
    return cov / float(np.mean((w**2).sum(1))) if normalise and other is None else cov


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", type=int, default=8)
    args = ap.parse_args()
    store = Path(os.environ.get("IVMP_STORE", ROOT / "artifacts"))
    dirs = stage_dirs(store, args.run)
    model, rig, _ = _adjusted_model(dirs)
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
    for name in ("tilt", "pp"):
        for ax in ("u", "v"):
            g[f"p_{'centre' if name == 'pp' else name}_{ax}"] = (
                a * view["sin"].to_numpy() * view[f"{name}_{ax}"].to_numpy()
            )
    print(f"run {args.run}: {len(rows)} used observations in {rows['image_id'].nunique()} images")
    _quantiles(rows, g)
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
