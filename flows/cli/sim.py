"""`ivmp sim start`: every device simulator on a pty, port names printed, until stopped."""

from __future__ import annotations

import argparse

NAME = "sim"
HELP = "device simulators on pseudo-terminals: start (prints port names)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["start"])
    p.add_argument(
        "sim_args",
        nargs=argparse.REMAINDER,
        help="options of `ivmp sim start --help` (--config DIR, --seed, --time-scale, ...)",
    )


def run(args: argparse.Namespace) -> int:
    from devices.sim.cli import main as sim_main

    return sim_main(list(args.sim_args))
