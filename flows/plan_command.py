"""`ivmp plan [--scene FILE] [--target-u-mm U] [--set k=v] [--json]`: the plan, its predicted
flatness uncertainty and campaign time, without a server, a store or any image (contract 15)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def stage_params(cfg: Any) -> Any:
    """The plan stage's parameters of a resolved inspection config (as the pipeline builds them)."""
    from tasks import plan

    return plan.PlanStageParams(
        scene=cfg.scene,
        rig=cfg.rig,
        plan=cfg.plan,
        kinematics=plan.kinematics_from(cfg.acquire.devices),
        plate=cfg.calibrate.plate,
        views=cfg.calibrate.views,
    )


def apply_design(cfg: Any) -> Any:
    """``cfg`` designed to its ``plan.target_flatness_u_mm`` (unchanged without one): the plan's
    design moves and the calibration's plate views, so the whole run follows the design."""
    if cfg.plan.target_flatness_u_mm is None:
        return cfg
    from tasks import plan

    design = plan.design_config(stage_params(cfg))
    calibrate = cfg.calibrate.model_copy(update={"views": design.views})
    return cfg.model_copy(update={"plan": design.params, "calibrate": calibrate})


def plan_stage_params(args: argparse.Namespace) -> Any:
    """The plan stage's parameters as `ivmp demo` would resolve them, designed to the target."""
    from flows.commands import demo_config

    demo_args = argparse.Namespace(
        scene=args.scene, seed=0, quick=False, set=list(args.set), target_u_mm=args.target_u_mm
    )
    return stage_params(demo_config(demo_args))


def run_keys(record: dict[str, Any]) -> dict[str, Any]:
    """The demo JSON's prediction keys (contract 15): ``predicted_flatness_u_mm``,
    ``predicted_campaign_s`` (stations and plate campaign) and ``predicted_acquisition_s`` (the
    stations alone) from the plan stage, ``campaign_s`` = the simulated clock at the
    acquisition's last trigger (physical seconds since the simulators started; compare it with
    ``predicted_acquisition_s``)."""
    from tasks.schemas import IMAGES
    from tasks.store import Store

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


def plan_command(args: argparse.Namespace) -> int:
    from tasks import plan

    params = plan_stage_params(args)
    result, reasons, pred, ct = plan.plan_and_predict(params)
    out = plan.summary(result, pred, ct, params)
    if args.json:
        print(json.dumps(out, default=float))
        return 0
    print(
        f"{out['n_stations']} stations, {out['n_images']} images, {out['plate_views']} plate views"
    )
    if "predicted_flatness_u_mm" in out:
        mode = out["predicted_weakest_mode"]
        worst = out["predicted_worst_sigma"]
        print(
            f"predicted flatness u {out['predicted_flatness_u_mm']:.4f} mm; weakest mode: "
            f"{mode['shape']} ({mode['sigma_mm']:.4f} mm at its peak); worst sigma z "
            f"{worst['sz_mm']:.4f} mm at x={worst['x_mm']:.0f} y={worst['y_mm']:.0f} mm "
            f"(prediction {out['prediction_seconds']:.1f} s)"
        )
    else:
        print(out.get("prediction_note", "no prediction"))
    parts = ", ".join(f"{k} {v:.0f} s" for k, v in out["campaign_breakdown_s"].items())
    print(f"predicted campaign {out['predicted_campaign_s']:.0f} s ({parts})")
    if out["design_moves"]:
        print(f"design moves: {', '.join(out['design_moves'])}", file=sys.stderr)
    return 0
