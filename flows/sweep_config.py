"""The grid file of `ivmp sweep RUN_ID --grid FILE` (a DE-PSO parameter sweep on a stored run).

The grid file is TOML: `[grid]` maps DE-PSO parameter names to lists of values (their cartesian
product is swept), `[base]` optionally fixes others. Each setting is one Prefect task mapped over
the chosen task runner (threads by default; Dask with `--runner dask [--address tcp://...]`, the
workers then need the store on a shared path). The results table is a stage `sweep` in the store
and the sweep is a run of its own, so it can be audited and compared.
"""

from __future__ import annotations

import itertools
import socket
import urllib.parse
from pathlib import Path
from typing import Any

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
