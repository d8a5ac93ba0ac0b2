"""Worker processes for the CPU-bound body of per-item tasks when the flow runs on threads.

Prefect's thread runner records every image's task run, but rendering and extraction hold the
GIL for most of their time, so on threads they use one core. With the pool enabled (the CLI's
default `--runner threads` enables it, `flows.task_runners.make_task_runner`), a task hands its
pure, picklable work to `run(fn, *args)` and its thread waits, without the GIL, while a worker
process computes: every core works and Prefect still sees one task run per item. Where the
pool is not enabled (a process or Dask worker, whose process *is* the parallelism; a unit test)
`run` calls ``fn`` inline. The function and its inputs are the same either way, so the tables
are bit-identical with and without the pool.

The workers are spawned on first use (never at import or for a flow without per-item work),
one per core, and kept for the life of the process: a CLI command pays their start (~1 s of
imports each) once. They ignore Ctrl-C (the parent stops them), exit within a second when the
parent dies (even by SIGKILL) and import only what the work needs (the stage modules that hold
it, `tasks.stages.extract` and `tasks.stages.calibrate`: no Prefect).
"""

from __future__ import annotations

import atexit
import importlib
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

T = TypeVar("T")

_lock = threading.Lock()
_workers = 0  # 0 = disabled: work runs inline
_pool: ProcessPoolExecutor | None = None


class ComputePoolError(RuntimeError):
    """A worker process died (killed, or out of memory); one-line message."""


def _init_worker(parent_pid: int) -> None:
    """Ignore Ctrl-C (the parent stops the pool) and die with the parent, even a SIGKILLed one.

    A watchdog thread rather than Linux's PR_SET_PDEATHSIG: that signal fires when the *thread*
    that spawned the worker ends, and the executor spawns workers on demand from whichever
    thread submits (a Prefect task thread that ends long before the process). When the last
    worker has gone, the resource tracker reads EOF on its pipe and exits too."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _watch_parent(parent_pid: int, period_s: float = 0.5) -> None:
    while os.getppid() == parent_pid:
        time.sleep(period_s)
    os._exit(1)  # orphaned: reparented to init (or a subreaper)


def enable(workers: int) -> None:
    """Run `run`/`submit` work in `workers` processes from now on (0 or 1: inline)."""
    global _workers
    with _lock:
        _workers = workers if workers > 1 else 0


def shutdown() -> None:
    """Stop the workers (pending work is cancelled); `run` is inline until enabled again."""
    global _pool, _workers
    with _lock:
        pool, _pool, _workers = _pool, None, 0
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


atexit.register(shutdown)


def executor() -> Executor | None:
    """The pool (started now if enabled and not yet running), or None when work runs inline."""
    global _pool
    with _lock:
        if _workers == 0:
            return None
        if _pool is None:
            _pool = ProcessPoolExecutor(
                max_workers=_workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(os.getpid(),),
            )
        return _pool


def submit(fn: Callable[..., T], *args: Any) -> Future[T]:
    """``fn(*args)`` in a worker (a done future computed here when the pool is off)."""
    pool = executor()
    if pool is None:
        done: Future[T] = Future()
        try:
            done.set_result(fn(*args))
        except BaseException as exc:
            done.set_exception(exc)
        return done
    try:
        return pool.submit(fn, *args)
    except BrokenProcessPool:
        shutdown()
        raise ComputePoolError(_BROKEN) from None


def result(future: Future[T]) -> T:
    """The future's value; a dead worker becomes one line instead of a pool traceback."""
    try:
        return future.result()
    except BrokenProcessPool:
        shutdown()
        raise ComputePoolError(_BROKEN) from None


def run(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)``, in a worker process when the pool is enabled."""
    return result(submit(fn, *args))


# What the per-item work imports, loaded by `warm_up` (a worker's first job would otherwise pay it).
WORK_MODULES = (
    "tasks.stages.extract",
    "tasks.stages.calibrate",
    "ivmp_core.simulation.render",
    "ivmp_core.calibration.binocular",
    "ivmp_core.flatness.uncertainty",
    "tasks.reporting.figures",
    "matplotlib.pyplot",
)


def _import_modules(names: tuple[str, ...]) -> None:
    for name in names:
        importlib.import_module(name)


def warm_up(modules: tuple[str, ...] = WORK_MODULES) -> None:
    """Start the workers now and have each import `modules`, without waiting: for a caller with
    idle time ahead (the demo while its Prefect server starts). No-op when the pool is off."""
    pool = executor()
    if pool is not None:
        for _ in range(_workers):
            pool.submit(_import_modules, modules)


def map_in_order(fn: Callable[[Any], T], items: Iterable[Any]) -> Iterator[T]:
    """``fn(item)`` for each item, spread over the workers when the pool is enabled; yields
    the results in item order as they are ready (all items are submitted at the first one)."""
    futures = [submit(fn, item) for item in items]
    for future in futures:
        yield result(future)


_BROKEN = (
    "a compute worker process died (killed, or out of memory?); the stage's finished work is "
    "stored, rerun to go on"
)
