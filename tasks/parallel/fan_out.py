"""Per-item work of a stage (one image, one calibration view) on the flow's task runner.

A stage declares its per-item function as `ItemWork` (the function and the Prefect task name it
runs under) and maps it through `map_items`, so the task runner the flow was started with
(`flows/task_runners.py`: threads, a process pool, a Dask cluster) decides where the work runs;
the stage itself stays the same, Prefect-free, and its tables do not depend on the runner.
Prefect is imported only when a flow is running (it is then already loaded): a stage module, a
unit test calling `run_stage`, or a compute-pool worker never loads it through here.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

from tasks.progress import Progress

if TYPE_CHECKING:
    from prefect import Task


@dataclass(frozen=True)
class ItemWork:
    """A stage's per-item function ``fn(item, *shared)`` and the Prefect task it runs as in a
    flow: `name`, and `run_name`, a template of ``fn``'s arguments (``"extract-{image[1]}"``)."""

    fn: Callable[..., Any]
    name: str
    run_name: str


@cache
def item_task(work: ItemWork) -> Task[..., Any]:
    """The Prefect task of `work` (one per `ItemWork`, made on first use)."""
    from prefect import task

    return task(name=work.name, task_run_name=work.run_name)(work.fn)


def _in_flow() -> bool:
    if "prefect" not in sys.modules:  # no flow can be running without Prefect loaded
        return False
    from prefect.context import FlowRunContext

    return FlowRunContext.get() is not None


def map_items(
    work: ItemWork, items: Sequence[Any], *shared: Any, progress: Progress | None = None
) -> list[Any]:
    """``[work.fn(item, *shared) for item in items]`` on the running flow's task runner, in order.

    Results come back in item order whatever the runner, so the stage writes the same rows.
    Outside a flow (a unit test calling `run_stage` directly) the items run here, one by one.
    `progress` is updated as results come in (in item order) and closed at the end.
    """
    results: list[Any] = []
    if not _in_flow():
        for item in items:
            results.append(work.fn(item, *shared))
            if progress is not None:
                progress.update(len(results))
    else:
        from prefect import unmapped

        for f in item_task(work).map(list(items), *(unmapped(s) for s in shared)):
            results.append(f.result())
            if progress is not None:
                progress.update(len(results))
    if progress is not None:
        progress.close()
    return results
