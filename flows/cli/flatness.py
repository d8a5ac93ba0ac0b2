"""`ivmp flatness POINTS` (contract 1): a point file's flatness, with `--store` also a stored run."""

from __future__ import annotations

import argparse
from typing import Any

NAME = "flatness"
HELP = "flatness of a point file (CSV/Parquet with x,y,z in mm)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("points", metavar="POINTS")
    p.add_argument(
        "--method",
        choices=["exact", "de-pso", "lsq", "all"],
        default=None,
        help="beside the exact minimum zone, also compute DE-PSO (de-pso, all); default: config (all)",
    )
    p.add_argument(
        "--tolerance-mm",
        metavar="T",
        default=None,
        help="flatness tolerance: adds verdict (PASS, FAIL, NOT PROVEN) and decision_rule"
        " (report.decision_rule, default iso14253-1) to the output; = --set report.tolerance_mm=T",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--config", metavar="FILE", help="stage parameter TOML (sections as in configs/)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter, e.g. flatness.de_pso.population=30",
    )
    p.add_argument(
        "--store",
        nargs="?",
        const="",
        default=None,
        metavar="DIR",
        help="also record a run in the stage store (optionally at DIR)",
    )
    p.add_argument(
        "--refresh", action="store_true", help="with --store: recompute every stage (no cache)"
    )


def _points_arrays(df: Any) -> tuple[Any, Any]:
    xyz = df[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype="float64")
    panel = df["panel"].to_numpy() if df["panel"].notna().any() else None
    return xyz, panel


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flows.cli.output import print_flatness, print_json
    from flows.config import load_model
    from flows.run_config import PointsConfig
    from tasks.sources.point_files import read_points_file

    sets = [*([f'flatness.method="{args.method}"'] if args.method else []), *args.set]
    if args.tolerance_mm is not None:
        from ivmp_core.flatness.conformance import check_tolerance

        sets.append(f"report.tolerance_mm={check_tolerance(args.tolerance_mm)!r}")
    config = load_model(PointsConfig, args.config, sets)
    if args.store is None:
        from ivmp_core.flatness.evaluation import evaluate_flatness
        from tasks.flatness_uncertainty import (
            adaptive_note,
            no_uncertainty_reason,
            points_uncertainty,
            summary_with_uncertainty,
            verdict_keys,
        )

        points = read_points_file(args.points)
        xyz, panel = _points_arrays(points)
        result = evaluate_flatness(xyz, config.flatness, panel=panel)
        # sx_mm, sy_mm, sz_mm columns (contract 10) -> Monte Carlo uncertainty; none -> none.
        from tasks.progress import Progress

        bar = Progress("uncertainty", config.flatness.uncertainty.most_draws(), unit="draw")
        unc = points_uncertainty(
            points,
            config.flatness,
            progress=lambda d, _t: bar.update(d, adaptive_note(config.flatness)),
        )
        bar.close()
        why = no_uncertainty_reason(config.flatness, False, False)
        summary = summary_with_uncertainty(result, unc, why)
        summary.update(
            verdict_keys(summary, config.report.tolerance_mm, config.report.decision_rule)
        )
    else:
        from flows.launch import run_points_pipeline
        from flows.run_summary import stage_summary

        record = run_points_pipeline(
            Path(args.points), config, quiet=args.json, refresh=args.refresh
        )
        summary = stage_summary(record, "flatness")
    (print_json if args.json else print_flatness)(summary)
    return 0
