"""`run_concurrently`: a step that needs nothing still to come starts early; failures."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import pytest

from flows.pipeline_flow import run_concurrently


@dataclass(frozen=True)
class _Step:  # what run_concurrently reads of a Step
    name: str
    inputs: tuple[str, ...] = ()


STEPS = (
    _Step("plan"),
    _Step("acquire", ("plan",)),
    _Step("calibrate"),
    _Step("extract", ("acquire",)),
    _Step("reconstruct", ("acquire", "calibrate", "extract")),
)


def test_independent_step_runs_beside_the_chain_and_inputs_are_passed():
    started: dict[str, float] = {}
    threads: dict[str, str] = {}

    def run(step, inputs):
        started[step.name] = time.perf_counter()
        threads[step.name] = threading.current_thread().name
        assert set(inputs) == set(step.inputs)
        assert all(inputs[n] == f"ref-{n}" for n in step.inputs)
        time.sleep(0.3 if step.name in ("acquire", "calibrate") else 0.01)
        return f"ref-{step.name}"

    t0 = time.perf_counter()
    refs = run_concurrently(STEPS, run)  # type: ignore[arg-type]
    assert refs == {s.name: f"ref-{s.name}" for s in STEPS}
    # calibrate started with plan, before acquire finished: the two 0.3 s steps overlapped.
    assert started["calibrate"] < started["acquire"] + 0.1
    assert time.perf_counter() - t0 < 0.55
    assert threads["calibrate"] == "early-stage"
    assert threads["acquire"] == threads["extract"] == threading.current_thread().name


def test_a_failed_early_step_stops_the_run_before_its_dependents():
    ran: list[str] = []

    def run(step, inputs):
        if step.name == "calibrate":
            raise ValueError("not a calibration file")
        time.sleep(0.1)
        ran.append(step.name)
        return step.name

    with pytest.raises(ValueError, match="not a calibration file"):
        run_concurrently(STEPS, run)  # type: ignore[arg-type]
    assert "reconstruct" not in ran


def test_a_failure_in_the_chain_waits_for_the_early_step():
    finished: list[str] = []

    def run(step, inputs):
        if step.name == "acquire":
            raise RuntimeError("platform fault")
        time.sleep(0.3 if step.name == "calibrate" else 0.0)
        finished.append(step.name)
        return step.name

    with pytest.raises(RuntimeError, match="platform fault"):
        run_concurrently(STEPS, run)  # type: ignore[arg-type]
    assert "calibrate" in finished  # its stored stage stays reusable
