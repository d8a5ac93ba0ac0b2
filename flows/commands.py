"""CLI verbs that run pipelines: flatness, demo, rerun, runs, extract, calibrate, sim.

Each verb parses nothing (flows.cli did), loads config, and either calls a core function
directly (no store) or runs a Prefect flow against the managed server.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from flows.cli import _print_json
from flows.config import load_model
from ivmp_core.params import Params


class NotBuiltError(RuntimeError):
    """A verb whose stages are not built yet; the message says which."""


def _points_arrays(df: Any) -> tuple[Any, Any]:
    xyz = df[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype="float64")
    panel = df["panel"].to_numpy() if df["panel"].notna().any() else None
    return xyz, panel


def _print_flatness(summary: dict[str, Any]) -> None:
    n = summary["normal"]
    print(f"points               {summary['n_points']}")
    print(
        f"flatness (exact MZ)  {summary['flatness_mm']:.6f} mm   normal ({n[0]:+.6f}, {n[1]:+.6f}, {n[2]:+.6f})"
    )
    print(f"flatness (LSQ P-V)   {summary['lsq_flatness_mm']:.6f} mm")
    if summary.get("flatness_u_mm") is not None:
        lo, hi = summary["flatness_ci95_mm"]
        est = summary.get("flatness_estimate_mm", summary["flatness_corrected_mm"])
        print(
            f"estimate (bias-corr) {est:.6f} mm   95 % [{lo:.6f}, {hi:.6f}] mm"
            f" (U -{est - lo:.6f} / +{hi - est:.6f})   u {summary['flatness_u_mm']:.6f} mm"
            f"   noise bias {summary['flatness_bias_mm']:+.6f} mm"
        )
    if summary.get("verdict") is not None:
        print(
            f"verdict              {summary['verdict']}  ({summary.get('decision_rule')},"
            f" tolerance {summary.get('tolerance_mm')} mm): {summary.get('verdict_reason', '')}"
        )
    if summary.get("de_pso_flatness_mm") is not None:
        print(
            f"flatness (DE-PSO)    {summary['de_pso_flatness_mm']:.6f} mm   gap to exact "
            f"{summary['de_pso_flatness_mm'] - summary['flatness_mm']:+.2e} mm"
        )
    print(
        f"deviations           max {summary['max_dev_mm']:+.6f}  min {summary['min_dev_mm']:+.6f}  "
        f"rms {summary['rms_mm']:.6f} mm"
    )
    if summary.get("lp_agrees") is not None:  # None: the method ran no LP cross-check
        print(
            f"LP cross-check       {'agrees' if summary['lp_agrees'] else 'DISAGREES'} "
            f"({summary['lp_disagreement_mm']:.1e} mm)"
        )
    for label, sub in (summary.get("per_panel") or {}).items():
        print(f"  panel {label:<12} {sub['flatness_mm']:.6f} mm  ({sub['n_points']} points)")
    if summary.get("run_id"):
        print(f"run                  {summary['run_id']}  ({summary['run_dir']})")


def flatness_command(args: argparse.Namespace) -> int:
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
        record = run_points_pipeline(
            Path(args.points), config, quiet=args.json, refresh=args.refresh
        )
        summary = stage_summary(record, "flatness")
    (_print_json if args.json else _print_flatness)(summary)
    return 0


def run_points_pipeline(
    path: Path, config: Any, quiet: bool = False, refresh: bool = False
) -> dict[str, Any]:
    from tasks.sources.point_files import read_points_file

    read_points_file(path)  # fail on bad input before anything is started or stored
    from flows.server import use_server

    use_server(progress=not quiet)
    from flows.pipeline import run_flow
    from tasks.stages.points import source_params
    from tasks.storage.store import Store

    store = Store()
    run_id = store.new_run_id()
    source = {"points": source_params(path).model_dump(), "points_path": str(path.resolve())}
    from flows.pipeline import stage_names

    redo = tuple(stage_names("points")) if refresh else ()
    return run_flow(str(store.root), run_id, "points", config, source, refresh=redo, quiet=quiet)


def stage_summary(record: dict[str, Any], stage: str) -> dict[str, Any]:
    from tasks.storage.store import Store

    store = Store()
    ref = store.ref_from_run(record, stage)
    summary = json.loads((Path(ref.dir) / "summary.json").read_text())
    summary["run_id"] = record["run_id"]
    summary["run_dir"] = str(store.run_dir(record["run_id"]))
    if "report" in record["stages"]:
        summary["report"] = str(Path(store.ref_from_run(record, "report").dir) / "report.html")
        report = json.loads((Path(summary["report"]).parent / "report.json").read_text())
        v = report["verdict"]
        # Contract 16: PASS | FAIL | NOT PROVEN with a tolerance; the status says why not else.
        summary["verdict"] = v.get("verdict")
        summary["verdict_status"] = v["status"]
        summary["verdict_reason"] = v.get("reason")  # absent in reports stored before it
        summary["decision_rule"] = report.get("decision_rule")
        summary["tolerance_mm"] = report.get("tolerance_mm")
        summary["interval_validated"] = report.get("interval_validated", True)
        if report.get("interval_note"):
            summary["interval_note"] = report["interval_note"]
    summary["prefect_flow_run_url"] = (record.get("prefect_flow_run") or {}).get("url")
    return summary


# `--set` keys that name a run's source rather than a stage parameter: a new point file is a new
# `points` key (its content hash is taken now), never new content under the old one.
SOURCE_SETS = {"points.path": "points"}


def _rerun_source(parent: dict[str, Any], sets: list[str]) -> tuple[dict[str, Any], list[str]]:
    """(the rerun's source, the remaining --set items) with source overrides applied."""
    from flows.config import ConfigError, parse_value

    source = dict(parent.get("source") or {})
    rest = []
    for item in sets:
        key, _, raw = item.partition("=")
        pipeline = SOURCE_SETS.get(key.strip())
        if pipeline is None:
            rest.append(item)
            continue
        if str(parent.get("pipeline", "")).partition(":")[0] != pipeline:
            raise ConfigError(f"--set {key.strip()}: only for a {pipeline} run")
        from tasks.sources.point_files import read_points_file, source_params

        path = Path(str(parse_value(raw.strip()))).resolve()
        read_points_file(path)  # a bad file fails before anything is started or stored
        source["points"] = source_params(path).model_dump()
        source["points_path"] = str(path)
    return source, rest


def rerun_config(parent_id: str, sets: list[str]) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """The stored run `parent_id`, its config and its source with `sets` applied (no Prefect,
    no server)."""
    from flows.run_config import config_model
    from tasks.storage.store import Store, validate_run_id

    validate_run_id(parent_id)
    parent = Store().read_run(parent_id)
    source, config_sets = _rerun_source(parent, sets)
    model = config_model(str(parent.get("pipeline")))
    base = parent.get("config")
    return parent, load_model(model, None, config_sets, base=base or {}), source


def rerun_run(
    parent_id: str,
    from_stage: str,
    sets: list[str],
    quiet: bool = False,
    flow: Any = None,
    run_id: str | None = None,
) -> dict[str, Any]:
    """A new run of stored run `parent_id` reusing every stage upstream of `from_stage`.

    What `ivmp rerun` and the nightly flow both do. The caller has called `use_server` first.
    Returns the run id, its directory, the parent, its stages and (if computed) the flatness
    summary. `flow`: `run_flow` with a task runner (`--runner`), default the thread pool.
    `run_id`: the new run's id (the nightly derives it, so a retry rewrites the same run).
    """
    from tasks.storage.store import Store

    store = Store()
    parent, config, source = rerun_config(parent_id, sets)
    from flows.pipeline import check_outside, new_run_record, plan_rerun, run_flow

    # Refused before anything is recorded: a damaged reused stage, or an outside input (a
    # point file, replayed images) whose content is no longer what the keys record.
    reuse, _ = plan_rerun(store, parent, from_stage, config, source)
    check_outside(parent["pipeline"], config, source, skip=tuple(reuse))
    run_id = run_id or store.new_run_id()
    record = new_run_record(
        run_id, parent["pipeline"], config, source, parent=parent_id, from_stage=from_stage
    )
    record["overrides"] = list(sets)
    record = (flow or run_flow)(
        str(store.root),
        run_id,
        parent["pipeline"],
        config,
        source,
        reuse=reuse,  # the rest is computed, or reused when its key is already stored intact
        record=record,
        quiet=quiet,
    )
    out = {
        "run_id": run_id,
        "run_dir": str(store.run_dir(run_id)),
        "parent_run": parent_id,
        "stages": record["stages"],
    }
    if "flatness" in record["stages"]:
        out.update({k: v for k, v in stage_summary(record, "flatness").items() if k not in out})
    return out


def rerun_command(args: argparse.Namespace) -> int:
    from flows.task_runners import check_runner

    check_runner(args.runner, args.address)
    rerun_config(args.run_id, list(args.set))  # bad input fails before a server is started
    from flows.server import use_server

    use_server(progress=not args.json)
    out = rerun_run(
        args.run_id, args.from_stage, list(args.set), quiet=args.json, flow=_flow_with_runner(args)
    )
    if args.json:
        _print_json(out)
    else:
        print(f"run {out['run_id']} from {args.run_id} --from {args.from_stage}: {out['run_dir']}")
        if "flatness_mm" in out:
            print(f"flatness (exact MZ) {out['flatness_mm']:.6f} mm")
    return 0


def run_status(record: dict[str, Any]) -> str:
    """The recorded status, or "interrupted" for a "running" run whose process is gone
    (killed with SIGKILL, or the machine went down): nothing will ever finish it."""
    import os
    import socket

    status = str(record.get("status"))
    pid = record.get("pid")
    if status != "running" or not isinstance(pid, int) or pid <= 0:
        return status
    if record.get("host") not in (None, socket.gethostname()):
        return status  # another machine's process: cannot tell from here
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "interrupted"
    except PermissionError:
        pass  # alive, another user's
    return status


def runs_command(args: argparse.Namespace) -> int:
    from tasks.storage.store import Store, StoreError

    store = Store()
    rows: list[dict[str, Any]] = []
    for run_id in store.list_runs():
        try:
            rec = store.read_run(run_id)
        except StoreError:
            rows.append({"run_id": run_id, "status": "unreadable"})
            continue
        rows.append(
            {
                "run_id": run_id,
                "pipeline": rec.get("pipeline"),
                "status": run_status(rec),
                "parent_run": rec.get("parent_run"),
                "stages": list(rec.get("stages", {})),
            }
        )
    if args.json:
        _print_json(rows)
    else:
        for r in rows:
            print(
                f"{r['run_id']}  {r.get('pipeline', '?'):<10} {r.get('status', '?'):<9} "
                f"{','.join(r.get('stages', []))}"
            )
    return 0


def demo_config(args: argparse.Namespace) -> Any:
    """The inspection config of `ivmp demo`: scene file, --seed, --quick, then --set."""
    from flows.config import apply_overrides, build, load_toml
    from flows.inspection_config import InspectionConfig
    from ivmp_core.geometry.camera_model import PROFILES
    from ivmp_core.simulation.scene import SceneParams

    scene_data = load_toml(args.scene) if args.scene else {}
    scene = build(SceneParams, scene_data, str(args.scene or "default scene"))  # names the file
    data: dict[str, Any] = {
        "scene": {**scene_data, "seed": args.seed},
        "acquire": {"seed": args.seed},
        "extract": {"code_bits": scene.targets.code_bits},  # read the codes the scene carries
    }
    sets = list(args.set)
    if getattr(args, "target_u_mm", None) is not None:  # network design (flows.plan_command)
        sets.append(f"plan.target_flatness_u_mm={args.target_u_mm!r}")
    if args.quick:
        # Reduced resolution = binned pixels; targets scaled by the binning image at the same
        # size in pixels as at full resolution, so extraction sees the same problem.
        binning = PROFILES["quick"].binning
        targets = SceneParams.model_validate(data["scene"]).targets
        data["scene"].setdefault("targets", {})["diameter_mm"] = targets.diameter_mm * binning
        data["camera_profile"] = "quick"
        # Fewer plate views keep the quick run's calibration short (10 still calibrate the
        # binned cameras to ~0.05 px; the full campaign has 16).
        data["calibrate"] = {"views": {"n_views": 10}}
    from devices.config import load_devices_config
    from devices.sim.simulator_set import DEFAULT_CONFIG_DIR

    if DEFAULT_CONFIG_DIR.is_dir():  # the vendor register maps and wiring of configs/devices/
        data["acquire"]["devices"] = load_devices_config(DEFAULT_CONFIG_DIR).model_dump(mode="json")
    data = apply_overrides(data, sets)
    source = f"{args.scene or 'default scene'}" + (f" with --set {' '.join(sets)}" if sets else "")
    config = build(InspectionConfig, data, source)
    # The demo's devices are simulated: run their clock fast (physics x time_scale) with driver
    # timeouts to match, whatever the camera resolution.
    config = config.model_copy(update={"acquire": config.acquire.fast_simulation()})
    from flows.plan_command import apply_design

    return apply_design(config.resolved())


def _flow_with_runner(args: argparse.Namespace) -> Any:
    """`run_flow` on the task runner of `--runner/--address` (per-image work: extract, calibrate)."""
    from flows.pipeline import run_flow
    from flows.task_runners import make_task_runner

    runner = make_task_runner(getattr(args, "runner", "threads"), getattr(args, "address", None))
    return run_flow.with_options(task_runner=runner)


def run_demo(args: argparse.Namespace) -> dict[str, Any]:
    """One simulated inspection as `ivmp demo` runs it; returns its run record."""
    from flows.task_runners import check_runner

    check_runner(args.runner, args.address)  # bad input fails before a server is started
    from flows.memory_limit import check_demo_memory

    check_demo_memory(args)  # a scene too large for the memory: one line, before anything
    from flows.server import use_server_soon

    # The server starts while the config is built and the pipeline imported (~5 s of a
    # demo's ~10 s server start); a config error leaves it running for the next command.
    server = use_server_soon(progress=not args.json)
    config = demo_config(args)
    from flows.pipeline import stage_names
    from tasks.storage.store import Store

    store = Store()
    run_id = store.new_run_id()
    pipeline = (
        "observations" if getattr(args, "simulate", "images") == "observations" else "inspection"
    )
    redo = tuple(stage_names(pipeline)) if args.refresh else ()
    flow = _flow_with_runner(args)
    from tasks.parallel import compute_pool

    compute_pool.warm_up()  # the workers import while the server finishes its start
    server.wait()
    record = flow(
        str(store.root),
        run_id,
        pipeline,
        config,
        {"quiet": bool(args.json), "simulation": getattr(args, "simulate", "images")},
        refresh=redo,
        quiet=args.json,
    )
    return record


def demo_command(args: argparse.Namespace) -> int:
    if getattr(args, "repeat", 1) != 1 or getattr(args, "reference_out", None):
        from flows.campaign import demo_campaign  # --repeat N, --reference-out FILE

        return demo_campaign(args)
    record = run_demo(args)
    summary = stage_summary(record, "flatness")
    from flows.plan_command import run_keys

    summary.update(run_keys(record))
    if getattr(args, "simulate", "images") == "observations":
        from tasks.stages.observe import LABEL

        summary["simulation"] = "observations"
        summary["simulation_label"] = LABEL
        if not args.json:
            print(f"simulation           {LABEL}")
    (_print_json if args.json else _print_flatness)(summary)
    return 0


class ReprocessParams(Params):
    """`[reprocess]` of a dataset TOML: how the folder's images pair into rig stations."""

    pair: str | None = None  # regex with named groups camera and frame
    main_camera: str | None = None  # the camera group value of the main camera


def _reprocess_config(args: argparse.Namespace) -> tuple[ReprocessParams, dict[str, Any]]:
    """The dataset TOML (`--config`) split into its `[reprocess]` section and the inspection
    config; command-line `--pair`/`--main-camera` win over the file."""
    from flows.config import build, load_toml

    data = load_toml(args.config) if args.config else {}
    section = data.pop("reprocess", {})
    rp = build(ReprocessParams, section, f"{args.config} [reprocess]")
    update = {k: v for k, v in (("pair", args.pair), ("main_camera", args.main_camera)) if v}
    return rp.model_copy(update=update), data


def reprocess_command(args: argparse.Namespace) -> int:
    """Replay a folder of stored images through acquisition, then the downstream stages."""
    import sys

    from flows.config import apply_overrides, build, merge
    from flows.inspection_config import InspectionConfig
    from tasks.sources.image_pairing import pair_images

    rp, base = _reprocess_config(args)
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
    record = _flow_with_runner(args)(
        str(store.root), run_id, "replay", config, {"folder": str(args.folder)}, quiet=args.json
    )
    n_stations = len({f.station_id for f in replay.files})
    out = reprocess_output({**record, "run_id": run_id}, len(replay.files))
    out["n_stations"] = n_stations
    out["excluded_images"] = [
        {"image": Path(e.path).name, "reason": e.reason} for e in replay.excluded
    ]
    if args.json:
        _print_json(out)
    else:
        print(
            f"run {run_id}: {len(replay.files)} images replayed ({n_stations} stations, "
            f"{len(replay.excluded)} excluded); stages {', '.join(record['stages'])}"
        )
        if "flatness_mm" in out:
            _print_flatness(out)
        if out.get("excluded_target_ids"):
            print(f"left out (off the surface or listed)  {', '.join(out['excluded_target_ids'])}")
        if out.get("scale") == "unknown":
            print("scale unknown: lengths and flatness are scale-free relative values")
    return 0


def reprocess_output(record: dict[str, Any], n_images: int) -> dict[str, Any]:
    """What `reprocess --json` prints (contract 13): the run and, when it got that far, every key
    of its flatness summary (flatness, uncertainty, verdict, report path, `excluded_target_ids`,
    `scale`), as `demo --json` does."""
    from tasks.storage.store import Store

    store = Store()
    out: dict[str, Any] = {
        "run_id": record["run_id"],
        "run_dir": str(store.run_dir(record["run_id"])),
        "stages": record["stages"],
        "n_images": n_images,
    }
    if "flatness" in record["stages"]:
        summary = stage_summary(record, "flatness")
        out = {**summary, **out}
        out.setdefault("excluded_target_ids", [])
        out.setdefault("scale", None)
    return out


def extract_command(args: argparse.Namespace) -> int:
    """Contract 7: one JSON object per image; a bad image is reported and the others go on.

    With ``--code-family`` the family is decided from all the images given
    (`ivmp_core.targets.family_choice`) before any image's codes are printed."""
    import sys
    import time

    import pandas as pd
    from pydantic import ValidationError

    from flows.config import format_validation_error
    from ivmp_core.errors import InputError
    from ivmp_core.targets.code_consistency import demote_inconsistent
    from ivmp_core.targets.detection import Extraction, ExtractionParams, extract_targets
    from ivmp_core.targets.family_choice import choose_family
    from tasks.progress import Progress
    from tasks.sources.image_files import read_image

    given = {"code_bits": args.code_bits, "code_family": args.code_family}
    try:
        params = ExtractionParams(
            channel=args.channel, **{k: v for k, v in given.items() if v is not None}
        )
    except ValidationError as exc:
        raise InputError(f"extract: {format_validation_error(exc)}") from None
    done: list[tuple[str, Extraction | None, str | None, float]] = []
    failed = 0
    progress = Progress("extract", len(args.images), unit="image")
    for path in args.images:
        t0 = time.perf_counter()
        found: Extraction | None = None
        error: str | None = None
        try:
            found = extract_targets(read_image(path), params)
        except InputError as exc:
            error = str(exc)
            failed += 1
            print(
                f"ivmp: error: {path}: {exc}" if path not in str(exc) else f"ivmp: error: {exc}",
                file=sys.stderr,
            )
        done.append((path, found, error, time.perf_counter() - t0))
        progress.update(len(done))
    progress.close()
    extractions = [f for _, f, _, _ in done if f is not None]
    choice = choose_family(
        [f.family_codes or {} for f in extractions], params.code_family, len(done)
    )
    if params.code_family is not None:
        same = f" (decodes as {', '.join(choice.equivalent)})" if choice.equivalent else ""
        print(f"extract: code family {choice.family}{same}: {choice.reason}", file=sys.stderr)
    tables: dict[int, pd.DataFrame] = {}
    for k, (_, found, _, _) in enumerate(done):
        if found is not None:
            codes = (found.family_codes or {}).get(str(choice.family))
            t = found.targets if codes is None else found.targets.assign(code_id=codes)
            tables[k] = t.assign(image_id=str(k))
    demoted: dict[int, int] = {}
    if params.code_family is not None and tables:
        # The run-level check of the extract stage (`tasks.stages.extract.cross_check`).
        both = pd.concat(tables.values(), ignore_index=True)
        checked, _ = demote_inconsistent(both)
        start = 0
        for k, t in tables.items():
            part = checked["code_id"].iloc[start : start + len(t)]
            demoted[k] = int(t["code_id"].notna().sum() - part.notna().sum())
            tables[k] = t.assign(code_id=part.astype("Int64").array)
            start += len(t)
    results = []
    for k, (path, found, error, seconds) in enumerate(done):
        targets = tables[k].drop(columns="image_id") if k in tables else None
        rows = (
            []
            if targets is None
            else [
                {k: (None if v is None or v != v else v) for k, v in rec.items()}
                for rec in targets.astype(object).to_dict(orient="records")
            ]
        )
        results.append(
            {
                "image": path,
                "targets": rows,
                "n_targets": len(rows),
                "n_coded": sum(r["code_id"] is not None for r in rows),
                "n_uncoded": sum(r["code_id"] is None for r in rows),
                "code_family": (choice.family or found.code_family) if found else None,
                "code_family_choice": choice.as_dict() if params.code_family else None,
                "grey_conversion": found.grey_conversion if found else None,
                "n_too_large": found.n_too_large if found else None,
                "rejected": found.rejected if found else None,
                "uncoded_reasons": (
                    dict(found.uncoded or {}, **({"inconsistent across images": demoted[k]}))
                    if demoted.get(k)
                    else found.uncoded
                )
                if found
                else None,
                "error": error,
                "seconds": round(seconds, 4),
            }
        )
        if not args.json:
            ids = sorted(r["code_id"] for r in rows if r["code_id"] is not None)
            notes = (
                []
                if found is None or found.grey_conversion == "none"
                else [f"grey = {found.grey_conversion}"]
            )
            if found is not None and found.n_too_large:
                notes.append(f"{found.n_too_large} rejected as larger than max_diameter_px")
            print(
                f"{path}: {len(rows)} targets, {len(ids)} coded {ids}"
                + "".join(f"; {n}" for n in notes)
                if error is None
                else f"{path}: not processed"
            )
    if args.json:
        _print_json(results)
    return 2 if failed else 0


def sim_command(args: argparse.Namespace) -> int:
    """`ivmp sim start`: every device simulator on a pty, port names printed, until stopped."""
    from devices.sim.cli import main as sim_main

    return sim_main(list(args.sim_args))
