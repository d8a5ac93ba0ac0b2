"""The report's figures: matplotlib (Agg) from the stage tables to PNG bytes.

Every function takes plain tables (no store, no paths) and returns PNG bytes, so the report page
embeds them as data URIs and `figures/*.png` holds the same bytes. The deviation map is drawn in
the minimum-zone plane: the deviations are distances along its normal, so plotting them over
world x-y would distort a panel that is not level.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pandas as pd

# Colours that stay distinct for the common colour-vision deficiencies (Paul Tol's bright set).
AXIS_COLOURS = {"x": "#4477aa", "y": "#228833", "z": "#ee6677"}
CAMERA_COLOURS = {"main": "#4477aa", "assistant": "#ccbb44", "other": "#bbbbbb"}


@contextmanager
def _figure(width_in: float, height_in: float, dpi: int) -> Iterator[tuple[Any, Any]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(width_in, height_in), dpi=dpi)
    try:
        yield fig, ax
    finally:
        plt.close(fig)


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    # Fixed metadata: the same tables give the same bytes (matplotlib stamps its version only).
    fig.savefig(buf, format="png", bbox_inches="tight", metadata={"Software": None})
    return buf.getvalue()


def plane_axes(normal: np.ndarray, unit: str = "mm") -> tuple[np.ndarray, np.ndarray, str, str]:
    """Two in-plane unit axes for a plane with unit `normal` (3,), with their axis labels in
    `unit` (`verdict.unit_of`: mm, or "units" for a run of unknown scale).

    A plane within 30 deg of a world plane is drawn over that plane's world axes (a level panel
    shows x and y as the engineer knows them); otherwise over the plane's own axes, the first one
    the projection of the world axis least aligned with the normal.
    """
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    names = ("x", "y", "z")
    k = int(np.argmax(np.abs(n)))
    if abs(n[k]) >= np.cos(np.radians(30.0)):
        i, j = (a for a in range(3) if a != k)
        e1, e2 = np.eye(3)[i], np.eye(3)[j]
        return e1, e2, f"{names[i]} [{unit}]", f"{names[j]} [{unit}]"
    a = int(np.argmin(np.abs(n)))
    e1 = np.eye(3)[a] - n * n[a]
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return (
        e1,
        e2,
        f"along {names[a]}, in the zone plane [{unit}]",
        f"across, in the zone plane [{unit}]",
    )


def _hull_outline(uv: np.ndarray) -> np.ndarray:
    """Closed convex-hull polygon (m + 1, 2) of 2-D points (the panel outline as measured)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(uv)
    except (QhullError, ValueError):
        return uv[:0]
    ring = uv[hull.vertices]
    return np.vstack([ring, ring[:1]])


def deviation_map(
    points: pd.DataFrame,
    deviations: pd.DataFrame,
    normal: np.ndarray,
    contact_upper: list[int],
    contact_lower: list[int],
    dpi: int,
    unit: str = "mm",
) -> bytes:
    """Deviation from the minimum-zone mid plane at every target, over the panel outline.

    `points` and `deviations` are row-aligned (one row per target); contact indices are row
    positions of the points touching the upper and lower zone planes.
    """
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    e1, e2, xlabel, ylabel = plane_axes(normal, unit)
    uv = np.column_stack([xyz @ e1, xyz @ e2])
    dev = deviations["dev_mm"].to_numpy(dtype=float)
    span = np.ptp(uv, axis=0)
    width = 10.0
    height = float(np.clip(width * span[1] / max(span[0], 1e-9), 2.5, 7.0)) + 1.2
    with _figure(width, height, dpi) as (fig, ax):
        panels = points["panel"] if points["panel"].notna().any() else None
        groups = [uv] if panels is None else [uv[(panels == p).to_numpy()] for p in panels.unique()]
        for i, g in enumerate(groups):
            ring = _hull_outline(g)
            if len(ring):
                ax.plot(
                    ring[:, 0],
                    ring[:, 1],
                    color="#555555",
                    lw=1.0,
                    zorder=1,
                    label="panel outline (hull of the targets)" if i == 0 else None,
                )
        lim = float(np.nanmax(np.abs(dev))) or 1.0
        sc = ax.scatter(
            uv[:, 0],
            uv[:, 1],
            c=dev,
            cmap="RdBu_r",
            vmin=-lim,
            vmax=lim,
            s=26,
            edgecolors="#333333",
            linewidths=0.3,
            zorder=2,
        )
        for idx, marker, label in (
            (contact_upper, "^", "contact, upper zone plane"),
            (contact_lower, "v", "contact, lower zone plane"),
        ):
            if idx:
                ax.scatter(
                    uv[idx, 0],
                    uv[idx, 1],
                    marker=marker,
                    s=130,
                    facecolors="none",
                    edgecolors="black",
                    linewidths=1.4,
                    zorder=3,
                    label=label,
                )
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend(
            loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=8, frameon=False
        )
        cb = fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.02)
        cb.set_label(f"deviation from mid plane [{unit}]")
        ax.set_title(f"{len(dev)} targets; zone {dev.max() - dev.min():.4f} {unit}", fontsize=9)
        return _png(fig)


def deviation_histogram(deviations: pd.DataFrame, dpi: int, unit: str = "mm") -> bytes:
    dev = deviations["dev_mm"].to_numpy(dtype=float)
    with _figure(5.2, 3.3, dpi) as (fig, ax):
        ax.hist(dev, bins=min(40, max(8, len(dev) // 5)), color="#4477aa", edgecolor="white")
        for v, name in ((dev.min(), "lower zone plane"), (dev.max(), "upper zone plane")):
            ax.axvline(v, color="#ee6677", lw=1.2, ls="--")
            ax.annotate(
                name,
                (v, 0.96),
                xycoords=("data", "axes fraction"),
                fontsize=7,
                ha="left" if v < 0 else "right",
                va="top",
                color="#aa3344",
            )
        ax.set_xlabel(f"deviation from minimum-zone mid plane [{unit}]")
        ax.set_ylabel("targets")
        return _png(fig)


def sigma_along_panel(
    points: pd.DataFrame, normal: np.ndarray, dpi: int, unit: str = "mm"
) -> bytes:
    """Per-axis 1-sigma of every target against its position along the panel's first axis."""
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    e1, _, xlabel, _ = plane_axes(normal, unit)
    along = xyz @ e1
    with _figure(7.5, 3.3, dpi) as (fig, ax):
        for axis, colour in AXIS_COLOURS.items():
            s_um = points[f"s{axis}_mm"].to_numpy(dtype=float) * 1000.0
            ax.scatter(along, s_um, s=10, color=colour, label=f"s{axis}", alpha=0.8)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("1-sigma [um]" if unit == "mm" else f"1-sigma [1/1000 {unit}]")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, ncol=3)
        return _png(fig)


def _camera(image_id: str) -> str:
    for name in ("main", "assistant"):
        if image_id.endswith(name):
            return name
    return "other"


def residuals_per_image(residuals: pd.DataFrame, dpi: int) -> bytes:
    """RMS image residual of the used observations of every image, coloured by camera."""
    used = residuals[residuals["used"]]
    per = used.groupby("image_id", sort=True)["residual_px"].apply(
        lambda r: float(np.sqrt(np.mean(np.square(r))))
    )
    with _figure(10.0, 3.2, dpi) as (fig, ax):
        colours = [CAMERA_COLOURS[_camera(i)] for i in per.index]
        ax.bar(np.arange(len(per)), per.to_numpy(), color=colours, width=0.85)
        for cam, colour in CAMERA_COLOURS.items():
            if any(_camera(i) == cam for i in per.index):
                ax.bar([0], [0], color=colour, label=cam)
        ax.set_xlim(-1, len(per))
        if len(per) <= 80:  # few enough to name: a bad image is found by its id
            ax.set_xticks(np.arange(len(per)), list(per.index), rotation=90, fontsize=6)
        ax.set_xlabel(f"image ({len(per)} images)")
        ax.set_ylabel("RMS residual [px]")
        ax.legend(fontsize=8)
        return _png(fig)


def residual_histogram(residuals: pd.DataFrame, dpi: int) -> bytes:
    """Normalised residuals (residual / sigma) of the used observations, against chi(2)."""
    used = residuals[residuals["used"]]
    r = (used["residual_px"] / used["sigma_px"]).to_numpy(dtype=float)
    r = r[np.isfinite(r)]
    with _figure(5.2, 3.3, dpi) as (fig, ax):
        top = float(max(4.0, np.quantile(r, 0.999))) if len(r) else 4.0
        bins = np.linspace(0.0, top, 40)
        ax.hist(
            r,
            bins=bins,
            density=True,
            color="#4477aa",
            edgecolor="white",
            label=f"{len(r)} observations",
        )
        t = np.linspace(0.0, top, 200)
        # |(du, dv)| / sigma of a 2-D isotropic Gaussian follows the chi distribution, 2 dof.
        ax.plot(t, t * np.exp(-0.5 * t * t), color="#ee6677", label="expected (chi, 2 dof)")
        ax.set_xlabel("image residual / sigma")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
        return _png(fig)


def scale_bar_check(bars: pd.DataFrame, dpi: int) -> bytes:
    with _figure(5.2, 3.0, dpi) as (fig, ax):
        x = np.arange(len(bars))
        res_um = bars["residual_mm"].to_numpy(dtype=float) * 1000.0
        lim_um = bars["limit_mm"].to_numpy(dtype=float) * 1000.0
        ok = bars["passed"].to_numpy(dtype=bool)
        ax.bar(x, res_um, color=np.where(ok, "#228833", "#ee6677"), width=0.6)
        ax.scatter(x, lim_um, marker="_", s=400, color="black", label="+ limit")
        ax.scatter(x, -lim_um, marker="_", s=400, color="black", label="- limit")
        ax.axhline(0, color="#888888", lw=0.8)
        ax.set_xticks(x, [f"bar {b}" for b in bars["bar_id"]])
        ax.set_ylabel("measured - certified [um]")
        return _png(fig)


def convergence(conv: pd.DataFrame, exact_mm: float, dpi: int) -> bytes:
    """DE-PSO's best flatness per generation minus the exact minimum zone (log scale)."""
    with _figure(5.2, 3.3, dpi) as (fig, ax):
        gap = np.maximum(conv["gap_to_exact_mm"].to_numpy(dtype=float), 1e-12)
        ax.semilogy(conv["generation"], gap, color="#4477aa")
        ax.axhline(1e-6, color="#888888", lw=0.8, ls=":")
        ax.annotate("1 nm", (0, 1e-6), fontsize=7, va="bottom", color="#666666")
        ax.set_xlabel("generation")
        ax.set_ylabel("DE-PSO best - exact [mm]")
        ax.set_title(f"exact minimum zone {exact_mm:.6f} mm (gaps floored at 1e-12)", fontsize=9)
        return _png(fig)


def truth_errors(errors: pd.DataFrame, dpi: int) -> bytes:
    """Simulation check: per-target coordinate error against truth, per axis, as histograms."""
    with _figure(6.0, 3.3, dpi) as (fig, ax):
        err_um = {a: errors[f"d{a}_mm"].to_numpy(dtype=float) * 1000.0 for a in "xyz"}
        top = max(float(np.max(np.abs(v))) for v in err_um.values()) or 1.0
        bins = np.linspace(-top, top, 31)
        for axis, values in err_um.items():
            ax.hist(
                values,
                bins=bins,
                histtype="step",
                lw=1.6,
                color=AXIS_COLOURS[axis],
                label=f"d{axis} (rms {np.sqrt(np.mean(values**2)):.1f} um)",
            )
        ax.set_xlabel("measured - true, measured frame, after best-fit rigid transform [um]")
        ax.set_ylabel("targets")
        ax.legend(fontsize=8)
        return _png(fig)
