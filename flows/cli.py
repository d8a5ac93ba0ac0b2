"""The `ivmp` command line: argument parsing and dispatch, no algorithms.

Heavy packages (Prefect, pycolmap, OpenCV) are imported only inside the verbs that need them, so
`ivmp flatness FILE` starts fast. Every expected failure is one line on stderr and exit code 2;
an unexpected one is one line too (set IVMP_DEBUG=1 for the traceback).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

EXIT_BAD_INPUT = 2
EXIT_AUDIT_FAILED = 3


def _store_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--store", metavar="DIR", help="stage store root (default: $IVMP_STORE or ./artifacts)"
    )


def _runner_args(p: argparse.ArgumentParser) -> None:
    """`--runner/--address` of the verbs that run the inspection pipeline (`flows/task_runners.py`)."""
    p.add_argument(
        "--runner",
        choices=["threads", "processes", "dask"],
        default="threads",
        help="where per-image work runs (processes: every core; dask: a cluster)",
    )
    p.add_argument(
        "--address", metavar="tcp://host:port", help="Dask scheduler (with --runner dask)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ivmp",
        description="IVMP: photogrammetric flatness inspection of large surfaces from a mobile platform.",
    )
    parser.add_argument(
        "--version", action="store_true", help="print the software version and exit"
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")

    p = sub.add_parser("flatness", help="flatness of a point file (CSV/Parquet with x,y,z in mm)")
    p.add_argument("points", metavar="POINTS")
    p.add_argument(
        "--method",
        choices=["exact", "de-pso", "lsq", "all"],
        default=None,
        help="beside the exact minimum zone, also compute DE-PSO (de-pso, all); default: config (all)",
    )
    p.add_argument(
        "--tolerance-mm",
        metavar="T",
        default=None,
        help="flatness tolerance: adds verdict (PASS, FAIL, NOT PROVEN) and decision_rule"
        " (report.decision_rule, default iso14253-1) to the output; = --set report.tolerance_mm=T",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--config", metavar="FILE", help="stage parameter TOML (sections as in configs/)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter, e.g. flatness.de_pso.population=30",
    )
    p.add_argument(
        "--store",
        nargs="?",
        const="",
        default=None,
        metavar="DIR",
        help="also record a run in the stage store (optionally at DIR)",
    )
    p.add_argument(
        "--refresh", action="store_true", help="with --store: recompute every stage (no cache)"
    )

    p = sub.add_parser(
        "network", help="adjust an imported target network (AICON project), flatness, report"
    )
    p.add_argument("folder", metavar="DIR", help="project folder: one .phc, one .ior, a .scale")
    p.add_argument("--format", choices=["aicon"], default="aicon", help="project format")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--export", metavar="OUT", help="also write the result as AICON files into OUT")
    p.add_argument(
        "--config", metavar="FILE", help="parameter TOML (sections network, flatness, report)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter, e.g. network.exclude_points=[1087]",
    )
    _store_arg(p)

    p = sub.add_parser("demo", help="a complete simulated inspection, every stage, the report")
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
    _runner_args(p)
    _store_arg(p)

    p = sub.add_parser("plan", help="the plan, its predicted flatness u and campaign time")
    p.add_argument("--scene", metavar="FILE")
    p.add_argument("--target-u-mm", type=float, default=None, metavar="U")
    p.add_argument("--json", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")

    p = sub.add_parser("reprocess", help="run the pipeline on stored images (replay acquisition)")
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
    _runner_args(p)
    _store_arg(p)

    p = sub.add_parser("rerun", help="new run reusing every stage upstream of STAGE")
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument("--from", dest="from_stage", required=True, metavar="STAGE")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", action="store_true")
    _runner_args(p)
    _store_arg(p)

    p = sub.add_parser("audit", help="verify every file and the lineage of a stored run")
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument(
        "--recompute",
        action="store_true",
        help="also recompute the flatness from the stored points",
    )
    p.add_argument("--json", action="store_true")
    _store_arg(p)

    p = sub.add_parser("sweep", help="DE-PSO parameter sweep on a stored run")
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument("--grid", required=True, metavar="FILE")
    p.add_argument("--runner", choices=["threads", "dask"], default="threads")
    p.add_argument(
        "--address", metavar="tcp://host:port", help="Dask scheduler (with --runner dask)"
    )
    p.add_argument("--json", action="store_true")
    _store_arg(p)

    p = sub.add_parser("extract", help="target extraction on image files")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--code-bits", type=int, choices=[12, 14], default=None)
    p.add_argument(
        "--code-family",
        choices=["aicon12", "aicon14", "cern14", "auto"],
        default=None,
        help="code family of the rings (default: aicon<code-bits>, 14 bits); auto = the "
        "family with the most consistent decodes over all the images given",
    )
    p.add_argument(
        "--channel",
        choices=["luma", "green", "red", "blue"],
        default="luma",
        help="how a colour image becomes grey: luma = ITU-R BT.601 0.299 R + 0.587 G + "
        "0.114 B (OpenCV's weights; default), or one colour channel",
    )
    # Colour is converted by default now; the old opt-in is accepted and changes nothing.
    p.add_argument("--to-grey", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("calibrate", help="binocular calibration from board images")
    p.add_argument("--main", required=True, metavar="GLOB")
    p.add_argument("--assistant", required=True, metavar="GLOB")
    p.add_argument("--board", choices=["chessboard", "circles"], required=True)
    p.add_argument("--cols", type=int, required=True)
    p.add_argument("--rows", type=int, required=True)
    p.add_argument("--spacing-mm", type=float, required=True)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("runs", help="list the runs in the store")
    p.add_argument("--json", action="store_true")
    _store_arg(p)

    p = sub.add_parser(
        "compare",
        help="repeatability of runs of one panel, or a run against a reference instrument CSV",
    )
    p.add_argument("runs", nargs="+", metavar="RUN_ID")
    p.add_argument(
        "--reference", metavar="FILE", help="CSV target_id,x_mm,y_mm,z_mm[,sx_mm,sy_mm,sz_mm]"
    )
    p.add_argument(
        "--draws", type=int, default=200, help="Monte Carlo draws for the flatness uncertainty"
    )
    p.add_argument("--json", action="store_true")
    _store_arg(p)

    p = sub.add_parser(
        "nightly",
        help="nightly reprocessing: serve (on its cron) | run-now | deploy (work pool) | worker",
    )
    p.add_argument("action", choices=["serve", "run-now", "deploy", "worker"])
    p.add_argument("--config", metavar="FILE", help="nightly TOML (default: configs/nightly.toml)")
    p.add_argument("--json", action="store_true", help="run-now, deploy: print one JSON object")
    p.add_argument("--name", metavar="NAME", help="worker: its name (default: host-pid)")
    p.add_argument(
        "--limit", type=int, default=1, metavar="N", help="worker: flow runs at once (default 1)"
    )
    _store_arg(p)

    p = sub.add_parser(
        "server", help="the local Prefect server: start | stop | status | reset (corrupt database)"
    )
    p.add_argument("action", choices=["start", "stop", "status", "reset"])
    p.add_argument(
        "--no-ui", action="store_true", help="start: API only, no Prefect web UI (default: UI on)"
    )

    p = sub.add_parser(
        "sim", help="device simulators on pseudo-terminals: start (prints port names)"
    )
    p.add_argument("action", choices=["start"])
    p.add_argument(
        "sim_args",
        nargs=argparse.REMAINDER,
        help="options of `ivmp sim start --help` (--config DIR, --seed, --time-scale, ...)",
    )
    return parser


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, default=_json_default, allow_nan=False))


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


# -- verbs --------------------------------------------------------------------------------------
# Each verb names the module and function that implement it; the module is imported only when
# the verb runs, so a fast verb never pays for Prefect, pycolmap or OpenCV.
VERBS: dict[str, tuple[str, str]] = {
    "flatness": ("flows.commands", "flatness_command"),
    "demo": ("flows.commands", "demo_command"),
    "plan": ("flows.plan_command", "plan_command"),
    "rerun": ("flows.commands", "rerun_command"),
    "reprocess": ("flows.commands", "reprocess_command"),
    "runs": ("flows.commands", "runs_command"),
    "extract": ("flows.commands", "extract_command"),
    "calibrate": ("flows.calibrate", "calibrate_command"),
    "sim": ("flows.commands", "sim_command"),
    "audit": ("flows.audit", "audit_command"),
    "compare": ("flows.compare", "compare_command"),
    "sweep": ("flows.sweep", "sweep_command"),
    "server": ("flows.server", "server_command"),
    "nightly": ("flows.nightly", "nightly_command"),
    "network": ("flows.network", "network_command"),
}


def _verb(name: str) -> Callable[[argparse.Namespace], int]:
    import importlib

    module, func = VERBS[name]
    verb: Callable[[argparse.Namespace], int] = getattr(importlib.import_module(module), func)
    return verb


# Errors whose message is meant for the user as it stands (matched by class name so that this
# module imports nothing heavy).
_USER_ERRORS = {
    "InputError",
    "ConfigError",
    "StoreError",
    "ServerError",
    "SchemaError",
    "DeviceError",
    "NotBuiltError",
    "FileNotFoundError",
    "Timeout",
}


def _is_user_error(exc: BaseException) -> bool:
    return any(c.__name__ in _USER_ERRORS for c in type(exc).__mro__)


def _server_lost(exc: BaseException, msg: str) -> str | None:
    """One line for a Prefect API that stopped answering (`ivmp server stop` during a verb,
    before its run's server watch was on: `flows.server_watch`), else None."""
    if "Failed to reach API" not in msg and type(exc).__name__ not in ("ConnectError",):
        return None
    url = os.environ.get("PREFECT_API_URL", "the Prefect server")
    return (
        f"the Prefect server at {url} stopped answering; what is stored is kept: "
        "`ivmp server start`, then `ivmp runs` and `ivmp rerun RUN --from STAGE` to finish a run"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from importlib.metadata import version

        print(f"ivmp {version('ivmp')}")
        return 0
    if not args.verb:
        parser.print_help()
        return EXIT_BAD_INPUT
    if getattr(args, "store", None):
        store = Path(args.store)
        if store.exists() and not store.is_dir():
            print(f"ivmp: error: --store {store}: is a file, not a directory", file=sys.stderr)
            return EXIT_BAD_INPUT
        os.environ["IVMP_STORE"] = str(store.resolve())
    try:
        return _verb(args.verb)(args)
    except KeyboardInterrupt:
        print("ivmp: interrupted; completed stages are kept in the store", file=sys.stderr)
        return 130
    except Exception as exc:  # the one place that turns failures into one line
        if os.environ.get("IVMP_DEBUG"):
            raise
        msg = " ".join(str(exc).split()) or type(exc).__name__
        if _is_user_error(exc):
            print(f"ivmp: error: {msg}", file=sys.stderr)
            return EXIT_BAD_INPUT
        if (lost := _server_lost(exc, msg)) is not None:
            print(f"ivmp: error: {lost}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(
            f"ivmp: internal error: {type(exc).__name__}: {msg} (IVMP_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
