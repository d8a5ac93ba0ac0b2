"""Per-item work of a stage (one image, one calibration view) on the flow's task runner.

A stage maps its per-image Prefect task through `map_items`, so the task runner the flow was
started with (`flows/task_runners.py`: threads, a process pool, a Dask cluster) decides where the
work runs; the stage itself stays the same and its tables do not depend on the runner.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from prefect import Task, unmapped
from prefect.context import FlowRunContext

from tasks.progress import Progress


def map_items(
    task: Task[..., Any], items: Sequence[Any], *shared: Any, progress: Progress | None = None
) -> list[Any]:
    """``[task(item, *shared) for item in items]`` on the running flow's task runner, in order.

    Results come back in item order whatever the runner, so the stage writes the same rows.
    Outside a flow (a unit test calling `run_stage` directly) the items run here, one by one.
    `progress` is updated as results come in (in item order) and closed at the end.
    """
    results: list[Any] = []
    if FlowRunContext.get() is None:
        for item in items:
            results.append(task.fn(item, *shared))
            if progress is not None:
                progress.update(len(results))
    else:
        for f in task.map(list(items), *(unmapped(s) for s in shared)):
            results.append(f.result())
            if progress is not None:
                progress.update(len(results))
    if progress is not None:
        progress.close()
    return results
