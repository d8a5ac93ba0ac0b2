"""Where a flow's per-item tasks run: `--runner threads|processes|dask [--address tcp://...]`.

- ``threads`` (default): Prefect's thread pool runs the tasks (one task run per image, recorded
  as usual); their CPU-bound bodies (render, extract, find the plate) go to `tasks.parallel.compute_pool`,
  one spawned process per core, because rendering and extraction hold the GIL for much of their
  time and on threads alone would use one core. ``IVMP_WORKERS=N`` sets the number of
  workers (and threads); ``IVMP_WORKERS=1`` runs everything in the CLI's process.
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
    worker_count()  # a bad IVMP_WORKERS
    if runner not in RUNNERS:
        raise ConfigError(f"--runner {runner!r}: use one of {', '.join(RUNNERS)}")
    if runner != "dask" and address:
        raise ConfigError("--address needs --runner dask")
    # Looked up, not imported: importing prefect_dask imports Prefect, which must wait until
    # `use_server` has pointed it at the server.
    if runner == "dask" and importlib.util.find_spec("prefect_dask") is None:
        raise ConfigError("--runner dask needs the dask extra: pip install 'ivmp[dask]'")


WORKERS_ENV = "IVMP_WORKERS"


def worker_count() -> int:
    """Cores to use: ``$IVMP_WORKERS`` if set (1 = no compute pool: everything in this process),
    else every core this process may run on."""
    raw = os.environ.get(WORKERS_ENV)
    if raw:
        try:
            n = int(raw)
        except ValueError:
            raise ConfigError(
                f"{WORKERS_ENV}={raw!r} is not a number of worker processes"
            ) from None
        if n < 1:
            raise ConfigError(f"{WORKERS_ENV}={raw!r}: need at least 1")
        return n
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)


def make_task_runner(runner: str = "threads", address: str | None = None) -> Any:
    """The Prefect task runner for ``runner`` (see the module docstring)."""
    check_runner(runner, address)
    workers = worker_count()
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

    from tasks.parallel import compute_pool

    compute_pool.enable(workers)
    return ThreadPoolTaskRunner(max_workers=workers)
