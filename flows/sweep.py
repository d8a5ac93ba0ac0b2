"""`ivmp sweep RUN_ID --grid FILE`: DE-PSO parameter sweep on a stored run.

The grid file is TOML: `[grid]` maps DE-PSO parameter names to lists of values (their cartesian
product is swept), `[base]` optionally fixes others. Each setting is one Prefect task mapped over
the chosen task runner (threads by default; Dask with `--runner dask [--address tcp://...]`, the
workers then need the store on a shared path). The results table is a stage `sweep` in the store
and the sweep is a run of its own, so it can be audited and compared.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import socket
import sys
import urllib.parse
from pathlib import Path
from typing import Any

from flows.cli import _print_json
from flows.config import ConfigError, build, load_toml

SWEEP_KEYS = ("population", "generations", "F", "CR", "w", "c1", "c2", "seed")


def load_grid(path: Path | str) -> list[dict[str, Any]]:
    """The settings of a grid file, in a stable order (last key varies fastest)."""
    from ivmp_core.flatness.evaluation import DePsoParams

    data = load_toml(path)
    unknown = set(data) - {"grid", "base"}
    if unknown:
        raise ConfigError(
            f"{path}: unknown section(s) {', '.join(sorted(unknown))} (use [grid] and [base])"
        )
    grid = data.get("grid")
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(f"{path}: [grid] section with at least one parameter list is required")
    base = data.get("base", {})
    fields = set(DePsoParams.model_fields)
    for key in [*grid, *base]:
        if key not in fields:
            raise ConfigError(
                f"{path}: unknown DE-PSO parameter {key!r} (known: {', '.join(sorted(fields))})"
            )
    names = list(grid)
    lists = [v if isinstance(v, list) else [v] for v in grid.values()]
    if any(not v for v in lists):
        raise ConfigError(f"{path}: empty value list in [grid]")
    settings = []
    for combo in itertools.product(*lists):
        values = {**base, **dict(zip(names, combo, strict=True))}
        settings.append(build(DePsoParams, values, f"{path} setting {values}").model_dump())
    return settings


def check_dask_address(address: str, timeout_s: float = 3.0) -> tuple[str, int]:
    """(host, port) of a `tcp://host:port` scheduler address that accepts a connection now;
    else a one-line ConfigError (malformed, or nothing listening), before anything is recorded."""
    try:
        parts = urllib.parse.urlsplit(address)
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if parts_ok := (address.startswith(("tcp://", "tls://")) and host and port):
        try:
            with socket.create_connection((host, port), timeout=timeout_s):
                pass
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            raise ConfigError(
                f"--address {address}: no Dask scheduler reachable ({reason})"
            ) from None
    if not parts_ok or host is None or port is None:
        raise ConfigError(f"--address {address!r}: expected tcp://host:port")
    return host, port


def sweep_command(args: argparse.Namespace) -> int:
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
        _print_json(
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
