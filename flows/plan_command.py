"""`ivmp plan [--scene FILE] [--target-u-mm U] [--set k=v] [--json]`: the plan, its predicted
flatness uncertainty and campaign time, without a server, a store or any image (contract 15)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def plan_stage_params(args: argparse.Namespace) -> Any:
    """The plan stage's parameters as `ivmp demo` would resolve them, designed to the target."""
    from flows.commands import demo_config
    from tasks import plan

    demo_args = argparse.Namespace(scene=args.scene, seed=0, quick=False, set=list(args.set))
    if args.target_u_mm is not None:
        demo_args.set.append(f"plan.target_flatness_u_mm={args.target_u_mm!r}")
    cfg = demo_config(demo_args)
    params = plan.PlanStageParams(
        scene=cfg.scene,
        rig=cfg.rig,
        plan=cfg.plan,
        kinematics=plan.kinematics_from(cfg.acquire.devices),
        plate=cfg.calibrate.plate,
        views=cfg.calibrate.views,
    )
    if cfg.plan.target_flatness_u_mm is not None:
        design = plan.design_config(params)
        params = params.model_copy(update={"plan": design.params, "views": design.views})
    return params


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
