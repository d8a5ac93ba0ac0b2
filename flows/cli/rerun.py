"""`ivmp rerun RUN_ID --from STAGE` (contract 4): the rerun itself is `flows.rerun.rerun_run`."""

from __future__ import annotations

import argparse

from flows.cli.arguments import add_runner_arguments, add_store_argument

NAME = "rerun"
HELP = "new run reusing every stage upstream of STAGE"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument("--from", dest="from_stage", required=True, metavar="STAGE")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", action="store_true")
    add_runner_arguments(p)
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    from flows.cli.output import print_json
    from flows.launch import flow_with_runner
    from flows.rerun import rerun_config, rerun_run
    from flows.task_runners import check_runner

    check_runner(args.runner, args.address)
    rerun_config(args.run_id, list(args.set))  # bad input fails before a server is started
    from flows.server import use_server

    use_server(progress=not args.json)
    out = rerun_run(
        args.run_id,
        args.from_stage,
        list(args.set),
        quiet=args.json,
        flow=flow_with_runner(args.runner, args.address),
    )
    if args.json:
        print_json(out)
    else:
        print(f"run {out['run_id']} from {args.run_id} --from {args.from_stage}: {out['run_dir']}")
        if "flatness_mm" in out:
            print(f"flatness (exact MZ) {out['flatness_mm']:.6f} mm")
    return 0
