"""`ivmp network DIR --format aicon` (contract 14): an imported target network, adjusted, its
flatness, report. The files are parsed and checked before anything is started or stored
(`flows.network_config.check_project`); `--export OUT` writes the run's result in AICON's formats.
"""

from __future__ import annotations

import argparse
from typing import Any

from flows.cli.arguments import add_store_argument

NAME = "network"
HELP = "adjust an imported target network (AICON project), flatness, report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", metavar="DIR", help="project folder: one .phc, one .ior, a .scale")
    p.add_argument("--format", choices=["aicon"], default="aicon", help="project format")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--export", metavar="OUT", help="also write the result as AICON files into OUT")
    p.add_argument(
        "--config", metavar="FILE", help="parameter TOML (sections network, flatness, report)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter, e.g. network.exclude_points=[1087]",
    )
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flows.cli.output import print_json
    from flows.config import load_model
    from flows.network_config import NetworkConfig, check_project
    from tasks.sources.network_files import project_files, source_params

    config = load_model(NetworkConfig, args.config, args.set)
    files = project_files(Path(args.folder))
    check_project(files, config)
    from flows.server import use_server

    use_server(progress=not args.json)
    from flows.pipeline_flow import run_flow
    from flows.run_summary import stage_summary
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
        print_json(summary)
    else:
        _print_network(summary)
    return 0


def _network_summary(store: Any, record: dict[str, Any]) -> dict[str, Any]:
    import json
    from pathlib import Path

    ref = store.ref_from_run(record, "network_adjust")
    return dict(json.loads((Path(ref.dir) / "summary.json").read_text()))


def _print_network(s: dict[str, Any]) -> None:
    import sys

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
