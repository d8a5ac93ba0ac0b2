"""`ivmp network DIR --format aicon`: an imported target network, adjusted, its flatness, report.

Pipeline `network`: network_import (the project's files, keyed by their sha256) ->
network_orient (reconstruct from scratch) -> network_adjust (free network, photogrammetric
camera) -> flatness -> report. `--export OUT` writes the run's result in AICON's formats.
The files are parsed and checked before anything is started or stored.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pydantic import Field

from flows.cli import _print_json
from flows.config import load_model
from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.params import Params
from ivmp_core.photogrammetry.aicon_network import NetworkParams
from tasks.stages.report import ReportParams


class NetworkConfig(Params):
    """`ivmp network`: the network adjustment, flatness and report sections."""

    network: NetworkParams = Field(default_factory=NetworkParams)
    flatness: FlatnessParams = FlatnessParams()
    report: ReportParams = ReportParams()


def network_pipeline() -> tuple[Any, ...]:
    # imported here: Prefect must not load before `use_server` has set its API URL
    from flows.step import Step
    from tasks import prefect_tasks
    from tasks.stages import flatness as flatness_stage
    from tasks.stages import network_adjust, network_import
    from tasks.stages import report as report_stage

    return (
        Step(
            network_import.SPEC,
            prefect_tasks.network_import_task,
            lambda cfg, src: network_import.NetworkSource(**src["network"]),
            runtime=lambda src: {"paths": src["network_paths"]},
        ),
        Step(
            network_adjust.ORIENT_SPEC,
            prefect_tasks.network_orient_task,
            lambda cfg, src: network_adjust.NetworkOrientParams(
                exclude_points=cfg.network.exclude_points, start=cfg.network.start
            ),
            inputs=("network_import",),
        ),
        Step(
            network_adjust.ADJUST_SPEC,
            prefect_tasks.network_adjust_task,
            lambda cfg, src: cfg.network,
            inputs=("network_import", "network_orient"),
        ),
        Step(
            flatness_stage.SPEC,
            prefect_tasks.flatness_task,
            lambda cfg, src: cfg.flatness,
            inputs=("network_adjust",),
        ),
        Step(
            report_stage.SPEC,
            prefect_tasks.report_task,
            report_stage.stage_params,
            inputs=("network_adjust", "flatness"),
        ),
    )


def _precheck(files: dict[str, Path], config: NetworkConfig) -> None:
    """Parse and cross-check the files now: bad input fails before a run is recorded."""
    from ivmp_core.photogrammetry.aicon_format import parse_phc, parse_scale
    from ivmp_core.photogrammetry.aicon_network import network_inputs
    from ivmp_core.photogrammetry.photogrammetric_camera import parse_ior

    text = {role: path.read_text(encoding="latin-1") for role, path in files.items()}
    names = (
        files["phc"].name,
        files["ior"].name,
        files["scale"].name if "scale" in files else ".scale",
    )
    obs = parse_phc(text["phc"], names[0])
    cameras = parse_ior(text["ior"], names[1])
    distances = parse_scale(text["scale"], names[2]) if "scale" in text else []
    network_inputs(obs, cameras, distances, config.network, names)


def network_command(args: argparse.Namespace) -> int:
    from tasks.sources.network_files import project_files, source_params

    config = load_model(NetworkConfig, args.config, args.set)
    files = project_files(Path(args.folder))
    _precheck(files, config)
    from flows.server import use_server

    use_server(progress=not args.json)
    from flows.commands import stage_summary
    from flows.pipeline import run_flow
    from tasks.storage.store import Store

    store = Store()
    run_id = store.new_run_id()
    source = {
        "network": source_params(files).model_dump(),
        "network_paths": {role: str(p.resolve()) for role, p in files.items()},
    }
    record = run_flow(str(store.root), run_id, "network", config, source, quiet=args.json)
    summary = _network_summary(store, record)
    flat = stage_summary(record, "flatness")
    summary.update(
        run_id=flat["run_id"],
        run_dir=flat["run_dir"],
        report=flat.get("report"),
        flatness_mm=flat.get("flatness_mm"),
        verdict=flat.get("verdict"),
    )
    if args.export:
        from tasks.network_export import export_aicon

        summary["export"] = [str(p) for p in export_aicon(store, record, Path(args.export))]
    if args.json:
        _print_json(summary)
    else:
        _print_network(summary)
    return 0


def _network_summary(store: Any, record: dict[str, Any]) -> dict[str, Any]:
    import json

    ref = store.ref_from_run(record, "network_adjust")
    return dict(json.loads((Path(ref.dir) / "summary.json").read_text()))


def _print_network(s: dict[str, Any]) -> None:
    out = sys.stdout
    print(
        f"images / points      {s['n_images']} / {s['n_points']}  ({s['n_image_points']} image points)",
        file=out,
    )
    print(f"s0 (image)           {s['sigma0_mm']:.7f} mm   redundancy {s['redundancy']}", file=out)
    sx, sy, sz = s["rms_sigma_mm"]
    print(f"RMS sigma X/Y/Z      {sx:.5f} / {sy:.5f} / {sz:.5f} mm", file=out)
    for bar, length in s["scale_bars_mm"].items():
        print(f"distance {bar:<12}{length:.5f} mm (adjusted)", file=out)
    if s["outliers"]:
        print(f"outliers             {s['outliers']}", file=out)
    for image, why in s["left_out_images"]:
        print(f"left out             image {image}: {why}", file=out)
    if s.get("flatness_mm") is not None:
        print(f"flatness (exact MZ)  {s['flatness_mm']:.6f} mm", file=out)
    print(f"run                  {s['run_id']}  ({s['run_dir']})", file=out)
    if s.get("report"):
        print(f"report               {s['report']}", file=out)
    for path in s.get("export", []):
        print(f"exported             {path}", file=out)
