"""Network design: a config designed to its target flatness uncertainty, the plan stage's
parameters `ivmp plan` predicts from, and the prediction keys of a run (contract 15)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def apply_design(cfg: Any) -> Any:
    """``cfg`` designed to its ``plan.target_flatness_u_mm`` (unchanged without one): the plan's
    design moves and the calibration's plate views, so the whole run follows the design."""
    if cfg.plan.target_flatness_u_mm is None:
        return cfg
    from flows.inspection_config import plan_params
    from tasks.stages import plan

    design = plan.design_config(plan_params(cfg))
    calibrate = cfg.calibrate.model_copy(update={"views": design.views})
    return cfg.model_copy(update={"plan": design.params, "calibrate": calibrate})


def plan_stage_params(args: argparse.Namespace) -> Any:
    """The plan stage's parameters as `ivmp demo` would resolve them, designed to the target."""
    from flows.demo_config import demo_config

    demo_args = argparse.Namespace(
        scene=args.scene, seed=0, quick=False, set=list(args.set), target_u_mm=args.target_u_mm
    )
    from flows.inspection_config import plan_params

    return plan_params(demo_config(demo_args))


def run_keys(record: dict[str, Any]) -> dict[str, Any]:
    """The demo JSON's prediction keys (contract 15): ``predicted_flatness_u_mm``,
    ``predicted_campaign_s`` (stations and plate campaign) and ``predicted_acquisition_s`` (the
    stations alone) from the plan stage, ``campaign_s`` = the simulated clock at the
    acquisition's last trigger (physical seconds since the simulators started; compare it with
    ``predicted_acquisition_s``)."""
    from tasks.storage.schemas import IMAGES
    from tasks.storage.store import Store

    store = Store()
    out: dict[str, Any] = {}
    if "plan" in record["stages"]:
        ref = store.ref_from_run(record, "plan")
        summary = json.loads((Path(ref.dir) / "plan.json").read_text())
        out["predicted_flatness_u_mm"] = summary.get("predicted_flatness_u_mm")
        out["predicted_campaign_s"] = summary.get("predicted_campaign_s")
        out["predicted_acquisition_s"] = summary.get("predicted_acquisition_s")
        if "target_flatness_u_mm" in summary:
            out["target_flatness_u_mm"] = summary["target_flatness_u_mm"]
    if "acquire" in record["stages"]:
        images = store.read_table(store.ref_from_run(record, "acquire"), IMAGES)
        if "trigger_device_time_us" in images:
            out["campaign_s"] = float(images["trigger_device_time_us"].max()) / 1e6
    return out
