"""Where a flow's per-item tasks run: `--runner threads|processes|dask [--address tcp://...]`.

- ``threads`` (default): Prefect's thread pool. Extraction and rendering hold the GIL for much
  of their time, so threads use about one core.
- ``processes``: Prefect's `ProcessPoolTaskRunner`, one worker per core (spawned: each imports
  Prefect and OpenCV again, ~1 s, paid once per run); every core works on the images.
- ``dask``: `prefect_dask.DaskTaskRunner` on the scheduler at ``--address`` (workers there need
  this package and the store on a shared path), or a temporary local cluster without one.

`PREFECT_API_URL` must be set before a process or Dask runner starts its workers (`use_server`
does it), or every worker starts a server of its own. Entry points that use processes need the
``if __name__ == "__main__":`` guard (the ``ivmp`` console script has it).
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any, Literal

from flows.config import ConfigError

Runner = Literal["threads", "processes", "dask"]
RUNNERS: tuple[str, ...] = ("threads", "processes", "dask")


def check_runner(runner: str, address: str | None) -> None:
    """One-line errors for an unusable choice, before anything is started."""
    if runner not in RUNNERS:
        raise ConfigError(f"--runner {runner!r}: use one of {', '.join(RUNNERS)}")
    if runner != "dask" and address:
        raise ConfigError("--address needs --runner dask")
    # Looked up, not imported: importing prefect_dask imports Prefect, which must wait until
    # `use_server` has pointed it at the server.
    if runner == "dask" and importlib.util.find_spec("prefect_dask") is None:
        raise ConfigError("--runner dask needs the dask extra: pip install 'ivmp[dask]'")


def make_task_runner(runner: str = "threads", address: str | None = None) -> Any:
    """The Prefect task runner for ``runner`` (see the module docstring)."""
    check_runner(runner, address)
    workers = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    if runner == "processes":
        from prefect.task_runners import ProcessPoolTaskRunner

        return ProcessPoolTaskRunner(max_workers=workers)
    if runner == "dask":
        from prefect_dask import DaskTaskRunner

        if address:
            return DaskTaskRunner(address=address)
        return DaskTaskRunner(
            cluster_kwargs={
                "n_workers": workers,
                "threads_per_worker": 1,
                "dashboard_address": None,
            }
        )
    from prefect.task_runners import ThreadPoolTaskRunner

    return ThreadPoolTaskRunner(max_workers=workers)
