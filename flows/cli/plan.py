"""`ivmp plan [--scene FILE] [--target-u-mm U] [--set k=v] [--json]` (contract 15): the plan, its
predicted flatness uncertainty and campaign time, without a server, a store or any image."""

from __future__ import annotations

import argparse

NAME = "plan"
HELP = "the plan, its predicted flatness u and campaign time"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", metavar="FILE")
    p.add_argument("--target-u-mm", type=float, default=None, metavar="U")
    p.add_argument("--json", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from flows.plan_design import plan_stage_params
    from tasks.stages import plan

    with plan.one_blas_thread():  # nothing else runs in this process (see one_blas_thread)
        params = plan_stage_params(args)
        result, reasons, pred, ct = plan.plan_and_predict(params)
    out = plan.summary(result, pred, ct, params)
    if args.json:
        print(json.dumps(out, default=float))
        return 0
    print(
        f"{out['n_stations']} stations, {out['n_images']} images, {out['plate_views']} plate views"
        f" (calibration: {out['calibration_mode']})"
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
        if "prediction_note" in out:
            print(out["prediction_note"])
    else:
        print(out.get("prediction_note", "no prediction"))
    parts = ", ".join(f"{k} {v:.0f} s" for k, v in out["campaign_breakdown_s"].items())
    print(f"predicted campaign {out['predicted_campaign_s']:.0f} s ({parts})")
    if out["design_moves"]:
        print(f"design moves: {', '.join(out['design_moves'])}", file=sys.stderr)
    return 0
