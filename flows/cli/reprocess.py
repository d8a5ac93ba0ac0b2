"""`ivmp reprocess FOLDER` (contract 13): stored images replayed through acquisition, then the
downstream stages; the dataset TOML's `[reprocess]` is `flows.reprocess_config`."""

from __future__ import annotations

import argparse

from flows.cli.arguments import add_runner_arguments, add_store_argument

NAME = "reprocess"
HELP = "run the pipeline on stored images (replay acquisition)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", metavar="FOLDER")
    p.add_argument(
        "--main",
        default="*main*.png",
        metavar="GLOB",
        help="main-camera images (sorted = station order)",
    )
    p.add_argument("--assistant", default="*assistant*.png", metavar="GLOB")
    p.add_argument(
        "--pair",
        default=None,
        metavar="REGEX",
        help="pair images by name: named groups camera and frame, e.g. "
        "'(?P<camera>\\d{3})_(?P<frame>\\d{4})' (overrides the globs)",
    )
    p.add_argument(
        "--main-camera", default=None, metavar="LABEL", help="camera group value of the main camera"
    )
    p.add_argument("--config", default=None, metavar="FILE", help="dataset TOML (configs/datasets)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", action="store_true")
    add_runner_arguments(p)
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    """Replay a folder of stored images through acquisition, then the downstream stages."""
    import sys
    from pathlib import Path

    from flows.cli.output import print_flatness, print_json
    from flows.config import apply_overrides, build, merge
    from flows.inspection_config import InspectionConfig
    from flows.launch import flow_with_runner
    from flows.reprocess_config import reprocess_config
    from flows.run_summary import reprocess_output
    from tasks.sources.image_pairing import pair_images

    rp, base = reprocess_config(args)
    replay = pair_images(
        args.folder,
        rp.pair,
        main_camera=rp.main_camera,
        main_glob=args.main,
        assistant_glob=args.assistant,
    )
    if not args.json:
        for ex in replay.excluded:
            print(f"reprocess: {Path(ex.path).name} excluded: {ex.reason}", file=sys.stderr)
    data = apply_overrides(
        merge(base, {"acquire": {"replay": replay.model_dump(mode="json")}}), args.set
    )
    extract = data.setdefault("extract", {})
    if isinstance(extract, dict) and not {"code_family", "code_bits"} & set(extract):
        # Photographs from outside: let the run find their code family (and say which).
        extract["code_family"] = "auto"
    config = build(InspectionConfig, data, f"reprocess {args.folder}").resolved()
    from flows.task_runners import check_runner
    from ivmp_core.errors import InputError

    check_runner(args.runner, args.address)
    if config.calibrate.mode == "self":  # EXIF / config values checked before anything starts
        from tasks.self_calibration import starting_rig

        starting_rig(replay, config.calibrate.nominal)
    elif config.calibrate.rig_file is None:  # fail before anything is started or stored
        raise InputError(
            "reprocess needs the rig calibration: --set calibrate.rig_file=FILE (the JSON of "
            "`ivmp calibrate --json`)"
        )
    from flows.server import use_server

    use_server(progress=not args.json)
    from tasks.storage.store import Store

    store = Store()
    run_id = store.new_run_id()
    record = flow_with_runner(args.runner, args.address)(
        str(store.root), run_id, "replay", config, {"folder": str(args.folder)}, quiet=args.json
    )
    n_stations = len({f.station_id for f in replay.files})
    out = reprocess_output({**record, "run_id": run_id}, len(replay.files))
    out["n_stations"] = n_stations
    out["excluded_images"] = [
        {"image": Path(e.path).name, "reason": e.reason} for e in replay.excluded
    ]
    if args.json:
        print_json(out)
    else:
        print(
            f"run {run_id}: {len(replay.files)} images replayed ({n_stations} stations, "
            f"{len(replay.excluded)} excluded); stages {', '.join(record['stages'])}"
        )
        if "flatness_mm" in out:
            print_flatness(out)
        if out.get("excluded_target_ids"):
            print(f"left out (off the surface or listed)  {', '.join(out['excluded_target_ids'])}")
        if out.get("scale") == "unknown":
            print("scale unknown: lengths and flatness are scale-free relative values")
    return 0
