"""`ivmp demo` (contract 2): a complete simulated inspection; with `--repeat N` or
`--reference-out FILE` a campaign of them (`flows.campaign`)."""

from __future__ import annotations

import argparse

from flows.cli.arguments import add_runner_arguments, add_store_argument

NAME = "demo"
HELP = "a complete simulated inspection, every stage, the report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", metavar="FILE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        metavar="N",
        help="N inspections of the same panel (acquisition seeds seed..seed+N-1), then compared",
    )
    p.add_argument(
        "--reference-out",
        metavar="FILE",
        help="also write a laser-tracker-like reference CSV of the simulated truth",
    )
    p.add_argument(
        "--quick", action="store_true", help="reduced camera resolution (well under a minute)"
    )
    p.add_argument(
        "--target-u-mm",
        type=float,
        default=None,
        metavar="U",
        help="design the plan to this predicted flatness uncertainty first (network design)",
    )
    p.add_argument(
        "--simulate",
        choices=("images", "observations"),
        default="images",
        help="images: render and extract (default); observations: projected target centres "
        "with extraction's noise model, no rendering or extraction (large networks)",
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--refresh", action="store_true", help="recompute every stage (no cache)")
    add_runner_arguments(p)
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "repeat", 1) != 1 or getattr(args, "reference_out", None):
        return _campaign(args)  # --repeat N, --reference-out FILE
    from flows.cli.output import print_flatness, print_json
    from flows.launch import run_demo
    from flows.plan_design import run_keys
    from flows.run_summary import stage_summary

    record = run_demo(args)
    summary = stage_summary(record, "flatness")
    summary.update(run_keys(record))
    if getattr(args, "simulate", "images") == "observations":
        from tasks.stages.observe import LABEL

        summary["simulation"] = "observations"
        summary["simulation_label"] = LABEL
        if not args.json:
            print(f"simulation           {LABEL}")
    (print_json if args.json else print_flatness)(summary)
    return 0


def _campaign(args: argparse.Namespace) -> int:
    from flows.campaign import run_campaign
    from flows.cli.output import print_json, print_reference, print_repeatability

    out = run_campaign(args, quiet=args.json)
    if args.json:
        print_json(out)
        return 0
    if "compare" in out:
        print_repeatability(out["compare"])
    if "reference" in out:
        print_reference(out["reference_compare"])
        print(f"reference written to {out['reference']} (tracker model 15 um + 6 um/m, k = 2)")
    return 0
