"""What the real run's images show around each dot: illumination planes, an area-based centre,
the viewing geometry (the measurements of `bench/real_centring_bias.py`).

Planes are least-squares fits of the grey levels (one 3-MAD clip) in DN and DN per px; centres
and predictors in px, our pixel convention (the first pixel's centre is (0, 0)).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from ivmp_core.photogrammetry.network import Network, camera_points


def fit_plane(img: np.ndarray, u: float, v: float, r_lo: float, r_hi: float) -> tuple[float, ...]:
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


def ring_offset(img: np.ndarray, u: float, v: float, a: float) -> tuple[float, float]:
    """(du, dv) px: the centroid of the grey levels above the median in the annulus 1.5-3.3 a
    (a coded target's sectors) from (u, v): where the ring's light sits, if it pulls the
    centre."""
    h, w = img.shape
    r_hi = 3.3 * a
    x0, x1 = max(int(u - r_hi) - 1, 0), min(int(u + r_hi) + 2, w)
    y0, y1 = max(int(v - r_hi) - 1, 0), min(int(v + r_hi) + 2, h)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    dx, dy = xx - u, yy - v
    r = np.hypot(dx, dy)
    sel = (r > 1.5 * a) & (r < r_hi)
    patch = img[y0:y1, x0:x1].astype(np.float64)
    wgt = np.clip(patch - np.median(patch[sel]), 0.0, None) * sel
    tot = wgt.sum()
    if tot <= 0:
        return (0.0, 0.0)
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
            bg = fit_plane(img, o["u_px"], o["v_px"], 1.35 * a, 1.85 * a)
            dot = fit_plane(img, o["u_px"], o["v_px"], 0.0, 0.6 * a)
            cen = centroid_offset(img, o["u_px"], o["v_px"], 1.3 * a, bg)
            ring = ring_offset(img, o["u_px"], o["v_px"], a) if o["has_ring"] else (0.0, 0.0)
            out.append((idx, *bg[:3], *dot[1:3], *cen, *ring))
        print(f"  gradients: {image_id}", file=sys.stderr, flush=True)
    g = pd.DataFrame(
        out,
        columns=[
            "idx",
            "bg_level",
            "bg_gu",
            "bg_gv",
            "dot_gu",
            "dot_gv",
            "cen_du",
            "cen_dv",
            "ring_du",
            "ring_dv",
        ],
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
