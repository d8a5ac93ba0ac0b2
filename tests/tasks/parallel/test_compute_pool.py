"""The compute pool: the same results in worker processes as inline, errors as one line."""

from __future__ import annotations

import os

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
from ivmp_core.targets.detection import ExtractionParams
from tasks.parallel import compute_pool
from tasks.stages.extract import extract_image_file


@pytest.fixture
def pool():
    compute_pool.enable(2)
    yield compute_pool
    compute_pool.shutdown()


def _raise_input_error(message: str) -> None:
    raise InputError(message)


def test_disabled_pool_runs_inline():
    compute_pool.shutdown()
    assert compute_pool.executor() is None
    assert compute_pool.run(os.getpid) == os.getpid()
    with pytest.raises(InputError, match="inline"):
        compute_pool.run(_raise_input_error, "inline")
    assert list(compute_pool.map_in_order(abs, [-3, 2, -1])) == [3, 2, 1]


def test_enabled_pool_runs_in_other_processes_in_order(pool):
    assert pool.run(os.getpid) != os.getpid()
    assert list(pool.map_in_order(abs, range(-20, 0))) == list(range(20, 0, -1))
    # An error in a worker arrives as itself, message intact (stages turn it into one line).
    with pytest.raises(InputError, match="^bad image$"):
        pool.run(_raise_input_error, "bad image")


def test_a_dead_worker_is_one_line_and_the_pool_recovers(pool):
    with pytest.raises(compute_pool.ComputePoolError, match="worker process died"):
        pool.run(os._exit, 3)
    # The broken pool is dropped; enabled again, new workers start.
    compute_pool.enable(2)
    assert pool.run(abs, -4) == 4


def test_extraction_and_monte_carlo_are_bit_identical_in_the_pool(pool, tmp_path):
    from tasks.sources.image_files import write_image

    rng = np.random.default_rng(5)
    image = rng.integers(0, 40, (300, 400), dtype=np.uint8)
    yy, xx = np.mgrid[:300, :400]
    for cx, cy in ((100.3, 80.7), (250.1, 200.4), (330.8, 90.2)):
        image[(xx - cx) ** 2 + (yy - cy) ** 2 < 49] = 220
    path = tmp_path / "dots.png"
    write_image(path, image)
    params = ExtractionParams()
    inline = extract_image_file(path, params)
    pooled = pool.run(extract_image_file, path, params)
    assert len(inline[0].targets) == 3
    assert inline[0].targets.equals(pooled[0].targets)

    pts = np.c_[rng.uniform(0, 1000, (40, 2)), rng.normal(0, 0.05, 40)]
    sigmas = np.full((40, 3), 0.004)
    p = UncertaintyParams(draws=600, seed=11, adaptive=False)
    a = flatness_uncertainty(pts, p, sigmas_mm=sigmas)
    b = flatness_uncertainty(pts, p, sigmas_mm=sigmas, map_blocks=pool.map_in_order)
    assert a == b
    assert a.figures[0].u_mm > 0


_OWNER = """
import os, sys, threading
from tasks.parallel import compute_pool
compute_pool.enable(2)
# Submit from a short-lived thread, as a Prefect task thread does: the workers must outlive it.
t = threading.Thread(target=lambda: compute_pool.run(os.getpid))
t.start(); t.join()
print(compute_pool.run(os.getpid), flush=True)  # the workers are alive after the thread ended
threading.Event().wait(60)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _children(pid: int) -> list[int]:
    from pathlib import Path

    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(c) for c in (task / "children").read_text().split()]
    return found


def test_workers_and_resource_tracker_die_with_a_killed_parent():
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    owner = subprocess.Popen(
        [sys.executable, "-c", _OWNER], cwd=root, stdout=subprocess.PIPE, text=True
    )
    try:
        assert owner.stdout.readline().strip().isdigit()
        pids = _children(owner.pid)
        # at least one worker and the resource tracker
        assert len(pids) >= 2 and all(_alive(p) for p in pids)
    finally:
        owner.send_signal(signal.SIGKILL)
        owner.wait()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    survivors = [p for p in pids if _alive(p)]
    for p in survivors:
        os.kill(p, signal.SIGKILL)
    assert not survivors, f"orphaned pool processes {survivors}"
