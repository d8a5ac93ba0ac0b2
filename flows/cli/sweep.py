"""`ivmp sweep RUN_ID --grid FILE` (contract 6): DE-PSO parameter sweep on a stored run; the grid
file is `flows.sweep_config`'s, the flow `flows.sweep_flow`'s."""

from __future__ import annotations

import argparse

from flows.cli.arguments import add_store_argument

NAME = "sweep"
HELP = "DE-PSO parameter sweep on a stored run"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument("--grid", required=True, metavar="FILE")
    p.add_argument("--runner", choices=["threads", "dask"], default="threads")
    p.add_argument(
        "--address", metavar="tcp://host:port", help="Dask scheduler (with --runner dask)"
    )
    p.add_argument("--json", action="store_true")
    add_store_argument(p)


def run(args: argparse.Namespace) -> int:
    import importlib.util
    import sys
    from pathlib import Path

    from flows.cli.output import print_json
    from flows.config import ConfigError
    from flows.sweep_config import SWEEP_KEYS, check_dask_address, load_grid
    from tasks.storage.store import Store, validate_run_id

    validate_run_id(args.run_id)
    store = Store()
    parent = store.read_run(args.run_id)
    settings = load_grid(args.grid)
    if args.runner != "dask" and args.address:
        raise ConfigError("--address needs --runner dask")
    if args.runner == "dask":
        # Found, not imported: prefect_dask imports Prefect, which must not read its settings
        # before `use_server` has named the server (else runs go to an ephemeral one).
        if importlib.util.find_spec("prefect_dask") is None:
            raise ConfigError("--runner dask needs the dask extra: pip install 'ivmp[dask]'")
        if args.address:
            check_dask_address(args.address)
    from flows.server import use_server

    use_server(progress=not args.json)
    from flows.sweep_flow import run_sweep

    record = run_sweep(
        store, parent, settings, runner=args.runner, address=args.address, quiet=args.json
    )
    ref = store.ref_from_run(record, "sweep")
    from tasks.storage.schemas import SWEEP_RESULTS

    table = store.read_table(ref, SWEEP_RESULTS)
    if args.json:
        print_json(
            {
                "run_id": record["run_id"],
                "run_dir": str(store.run_dir(record["run_id"])),
                "results": str(Path(ref.dir) / "sweep_results.parquet"),
                "rows": table.to_dict(orient="records"),
            }
        )
    else:
        cols = ["setting", *SWEEP_KEYS, "de_pso_flatness_mm", "error_mm", "iterations", "seconds"]
        print(
            table[cols].to_string(index=False, float_format=lambda v: f"{v:.3g}"), file=sys.stdout
        )
        print(f"sweep run {record['run_id']}: {Path(ref.dir) / 'sweep_results.parquet'}")
    return 0
