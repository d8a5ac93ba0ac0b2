"""Benchmark of the flatness engine: exact minimum zone vs baselines, DE-PSO on hull vs all points.

Deformed 2.5 m x 10 m panel (bow + twist + waves, +-1 mm peak, 0.01 mm measurement noise) with
n = 191, 1e4, 1e6 points. Rows, one run:

* ours exact: `minimum_zone` (LSQ frame, qhull, facet-vertex + edge-edge pairs), and the full
  `evaluate_flatness(method="exact")` (validation + LSQ + exact + HiGHS LP cross-check on hull);
* LP on all points: the same Chebyshev LP (HiGHS, re-solved in its own normal's frame) fed every
  point instead of the hull vertices;
* scipy DE: `scipy.optimize.differential_evolution(tol=0)` over the two tilt angles of the normal
  in the LSQ frame (same bounds as DE-PSO's initial box), on all points, vectorised;
* DE-PSO (defaults) on the hull vertices and on all points.

At 1e6, scipy DE and DE-PSO on all points are capped (see CAP_*) and their time extrapolated
per generation to the generations the uncapped run needs; such rows are marked "extrap.". Their
error is that of the run actually made, i.e. after the cap.

A second table runs DE-PSO variants over 10 panels x 3 seeds (191 points) to show why the
defaults are what they are.

Usage: .venv/bin/python bench/flatness.py [--quick]   (--quick: skip n = 1e6)
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
from scipy.optimize import differential_evolution

from ivmp_core.flatness.de_pso import DePsoParams, de_pso
from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
from ivmp_core.flatness.minimum_zone import chebyshev_zone, minimum_zone
from ivmp_core.flatness.plane_fit import fit_plane, to_plane_frame

T = TypeVar("T")

CAP_DE_GENERATIONS = 30  # scipy DE generations actually run at 1e6
CAP_DEPSO_GENERATIONS = 20  # DE-PSO generations actually run on all 1e6 points


def panel(n: int, seed: int = 0, kind: str = "mix", noise_mm: float = 0.01) -> np.ndarray:
    """(n, 3) mm: targets on a 10 m x 2.5 m panel, peak deviation 1 mm, at a 1e4 mm offset."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 10_000, n), rng.uniform(0, 2_500, n)
    u, v = x / 5_000 - 1, y / 1_250 - 1
    shapes = {
        "mix": 0.5 * u**2 + 0.3 * u * v + 0.2 * np.sin(5 * u),
        "bow": u**2 + 0.4 * v**2,
        "twist": u * v,
        "waves": np.sin(3 * np.pi * u + 0.3) * np.cos(2 * np.pi * v),
        "dent": -np.exp(-((u - 0.3) ** 2 + (v + 0.2) ** 2) / 0.05),
    }
    z = shapes[kind] - shapes[kind].mean()
    z /= np.abs(z).max()
    return np.column_stack([x, y, z + rng.normal(0, noise_mm, n)]) + 1e4


def best_time(f: Callable[[], T], repeats: int) -> tuple[T, float]:
    t0 = time.perf_counter()
    out = f()
    best = time.perf_counter() - t0
    for _ in range(repeats - 1):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return out, best


def scipy_de(local: np.ndarray, half_angle: float, maxiter: int) -> tuple[float, int, float]:
    """scipy's DE over tilt angles (a, b): normal ~ (tan a, tan b, 1) in the LSQ frame."""

    def width(x: np.ndarray) -> np.ndarray | float:
        single = x.ndim == 1
        x = x[:, None] if single else x  # the polishing step passes one (2,) point
        n = np.vstack([np.tan(x[0]), np.tan(x[1]), np.ones(x.shape[1])])
        n /= np.linalg.norm(n, axis=0)
        proj = local @ n
        w = proj.max(axis=0) - proj.min(axis=0)
        return float(w[0]) if single else w

    t0 = time.perf_counter()
    res = differential_evolution(
        width,
        bounds=[(-half_angle, half_angle)] * 2,
        tol=0.0,
        seed=0,
        maxiter=maxiter,
        vectorized=True,
        updating="deferred",
    )
    return float(res.fun), int(res.nit), time.perf_counter() - t0


def bench_size(n: int, rows: list[tuple[str, ...]], gen_need: dict[str, int]) -> None:
    pts = panel(n)
    repeats = 20 if n <= 1000 else (5 if n <= 10_000 else 1)
    zone, t_exact = best_time(lambda: minimum_zone(pts), repeats)
    exact = zone.flatness_mm
    res, t_eval = best_time(
        lambda: evaluate_flatness(pts, FlatnessParams(method="exact")), max(1, repeats // 2)
    )
    fit = fit_plane(pts)
    local = to_plane_frame(pts, fit)
    hull = zone.hull_vertices

    def row(name: str, secs: float, value: float, note: str = "") -> None:
        rows.append(
            (
                f"{n:>8d}",
                name,
                f"{secs:10.4f}",
                f"{secs / t_exact:9.1f}",
                f"{value:.10f}",
                f"{value - exact:+.1e}",
                note,
            )
        )

    row("ours exact (minimum_zone)", t_exact, exact, f"h={len(hull)} {zone.kind}")
    row(
        "ours evaluate_flatness(exact)",
        t_eval,
        res.flatness_mm,
        f"LP on hull off by {res.lp_disagreement_mm:.0e}",
    )
    lp, t_lp = best_time(lambda: chebyshev_zone(pts, fit.normal), 1 if n > 1000 else 3)
    row("LP on all points (HiGHS)", t_lp, lp.flatness_mm, f"{lp.iterations} solves")

    in_plane = float(min(np.ptp(local[:, 0]), np.ptp(local[:, 1])))
    half_angle = float(np.arcsin(min(1.0, 2 * fit.flatness_mm / in_plane)))
    if n < 1_000_000:
        w, nit, secs = scipy_de(local, half_angle, 1000)
        gen_need["scipy_de"] = nit
        row("scipy DE(tol=0) on angles, all pts", secs, w, f"{nit} generations")
    else:
        need = gen_need.get("scipy_de", 1000)
        w, nit, secs = scipy_de(local, half_angle, CAP_DE_GENERATIONS)
        row(
            "scipy DE(tol=0) on angles, all pts",
            secs / max(nit, 1) * need,
            w,
            f"extrap. {nit}->{need} gens; error after {nit}",
        )

    params = DePsoParams()
    on_hull = de_pso(pts[hull], params, fit)
    row(
        "DE-PSO on hull vertices",
        on_hull.seconds,
        on_hull.flatness_mm,
        f"{on_hull.iterations} generations",
    )
    if n < 1_000_000:
        on_all = de_pso(pts, params, fit)
        t_all = on_all.seconds
        row("DE-PSO on all points", t_all, on_all.flatness_mm, f"{on_all.iterations} generations")
    else:
        capped = de_pso(pts, params.model_copy(update={"generations": CAP_DEPSO_GENERATIONS}), fit)
        t_all = capped.seconds / capped.iterations * on_hull.iterations
        row(
            "DE-PSO on all points",
            t_all,
            capped.flatness_mm,
            f"extrap. {capped.iterations}->{on_hull.iterations} gens; error after {capped.iterations}",
        )
    rows.append(
        (
            f"{n:>8d}",
            "  DE-PSO all / hull time",
            f"{t_all / on_hull.seconds:10.1f}x",
            "",
            "",
            "",
            "",
        )
    )


def variants_table() -> list[tuple[str, ...]]:
    configs = {
        "defaults (w=0.3, c1=c2=0.5)": {},
        "textbook w=0.7, c1=c2=1.5": {"w": 0.7, "c1": 1.5, "c2": 1.5},
        "textbook, no renormalise": {"w": 0.7, "c1": 1.5, "c2": 1.5, "renormalise": False},
        "defaults, no renormalise": {"renormalise": False},
        "pure DE (w=c1=c2=0)": {"w": 0.0, "c1": 0.0, "c2": 0.0},
        "Eq. 13 rand/1 mutation": {"mutation": "rand/1"},
    }
    cases = [(k, s) for k in ("bow", "twist", "waves", "dent", "mix") for s in (1, 2)]
    data = []
    for kind, s in cases:
        pts = panel(191, seed=s, kind=kind)
        fit = fit_plane(pts)
        zone = minimum_zone(pts, fit)
        data.append((pts[zone.hull_vertices], fit, zone.flatness_mm))
    out: list[tuple[str, ...]] = []
    for name, cfg in configs.items():
        gaps, its, secs = [], [], []
        for hull_pts, fit, exact in data:
            for seed in range(3):
                r = de_pso(hull_pts, DePsoParams(seed=seed, **cfg), fit)  # type: ignore[arg-type]
                gaps.append(r.flatness_mm - exact)
                its.append(r.iterations)
                secs.append(r.seconds)
        g = np.array(gaps)
        out.append(
            (
                name,
                f"{g.max():.1e}",
                f"{np.median(g):.1e}",
                f"{int((g > 1e-6).sum())}/{len(g)}",
                f"{int(np.median(its))}",
                f"{1e3 * float(np.mean(secs)):.1f}",
            )
        )
    return out


def print_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    print(line)
    print("-" * len(line))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="skip n = 1e6")
    args = parser.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    rows: list[tuple[str, ...]] = []
    gen_need: dict[str, int] = {}
    for n in (191, 10_000) if args.quick else (191, 10_000, 1_000_000):
        bench_size(n, rows, gen_need)
    print()
    print_table(("n", "method", "seconds", "x ours", "flatness_mm", "error_mm", "note"), rows)
    print()
    print(
        "DE-PSO variants, 10 panels (bow/twist/waves/dent/mix x 2) x 3 seeds, 191 points, on hull:"
    )
    print_table(
        ("variant", "max gap mm", "median gap", "gap>1e-6", "median gens", "ms/run"),
        variants_table(),
    )
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
