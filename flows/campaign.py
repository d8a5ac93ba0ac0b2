"""Simulated measurement campaigns: `ivmp demo --repeat N` and `ivmp demo --reference-out FILE`.

The paper's experiments without hardware: N inspections of one simulated panel (same scene, so
the same targets and deformation; acquisition seeds seed, seed+1, ...: new image noise and new
platform positioning each time), compared as in Table 2; and a laser-tracker-like reference of
the simulated truth (`ivmp_core.simulation.tracker`, U = 15 um + 6 um/m, k = 2), compared with
the first inspection as in Tables 3-4. The reference file is written from the truth table of
the acquisition stage and is for comparisons only; nothing reads it back into a stage.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path
from typing import Any

from ivmp_core.errors import InputError
from ivmp_core.simulation.tracker import TrackerModel, tracker_reference

MAX_REPEAT = 50


def write_reference(record: dict[str, Any], path: Path, model: TrackerModel) -> Path:
    """Tracker-like reference CSV of a simulated run's truth (coded IDs; uncoded 'u-T<id>')."""
    import numpy as np

    from ivmp_core.simulation.scene import SceneParams, build_scene
    from tasks.storage.schemas import TRUTH_TARGETS
    from tasks.storage.store import Store

    store = Store()
    if "acquire" not in record.get("stages", {}) or not record.get("config", {}).get("scene"):
        raise InputError(f"run {record.get('run_id')} is not a simulated inspection: no truth")
    truth = store.read_table(store.ref_from_run(record, "acquire"), TRUTH_TARGETS)
    scene = build_scene(SceneParams.model_validate(record["config"]["scene"]))
    coded = {str(int(t)) for t, c in zip(scene.target_id, scene.code_id, strict=True) if c > 0}
    ids = [t if t in coded else f"u-T{t}" for t in truth["target_id"].astype(str)]
    panel = scene.kind == "panel"
    normal = np.asarray(scene.normal)[panel].mean(axis=0)
    ref = tracker_reference(ids, truth[["x_mm", "y_mm", "z_mm"]].to_numpy(), normal, model)
    path.parent.mkdir(parents=True, exist_ok=True)
    ref.to_csv(path, index=False, float_format="%.6f")
    return path


def run_campaign(args: argparse.Namespace, quiet: bool = False) -> dict[str, Any]:
    """`ivmp demo --repeat N [--reference-out FILE]`: N inspections (one line each on stderr
    unless `quiet`), their comparison (`compare`) and the reference's (`reference_compare`)."""
    from flows.compare import compare_reference, compare_runs
    from flows.launch import run_demo
    from flows.run_summary import stage_summary
    from ivmp_core.flatness.uncertainty import UncertaintyParams
    from tasks.storage.store import Store

    n = int(args.repeat)
    if not 1 <= n <= MAX_REPEAT:
        raise InputError(f"--repeat {n}: between 1 and {MAX_REPEAT}")
    summaries, records = [], []
    for k in range(n):
        one = copy.copy(args)
        one.repeat, one.reference_out = 1, None
        one.set = [*args.set, f"acquire.seed={args.seed + k}"]
        record = run_demo(one)
        summary = stage_summary(record, "flatness")
        records.append(record)
        summaries.append(summary)
        if not quiet:
            print(
                f"inspection {k + 1}/{n}: run {record['run_id']} flatness "
                f"{summary['flatness_mm']:.6f} mm",
                file=sys.stderr,
                flush=True,
            )
    store = Store()
    out: dict[str, Any] = {
        **summaries[-1],
        "runs": [{"run_id": s["run_id"], "flatness_mm": s["flatness_mm"]} for s in summaries],
    }
    if n >= 2:
        rep = compare_runs(store, [r["run_id"] for r in records])
        out["compare"] = {k: v for k, v in rep.items() if k != "per_target_std"}
    if args.reference_out:
        path = write_reference(records[0], Path(args.reference_out), TrackerModel(seed=args.seed))
        ref = compare_reference(store, records[0]["run_id"], path, UncertaintyParams(draws=200))
        out["reference"] = str(path)
        out["reference_compare"] = {k: v for k, v in ref.items() if k != "per_target"}
    return out
