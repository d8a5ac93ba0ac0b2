"""The trigger box driver against its simulator: every fault kind, and never a double fire."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from devices.errors import DeviceError, DeviceFaultError
from devices.platform import Platform
from devices.sim.devices import TriggerSim
from devices.sim.relay import Fault
from devices.sim.simulator_set import SimulatorSet, quick_config, run_simulators

CFG = quick_config(time_scale=50.0)
BUS = CFG.platform.buses["trigger"]
CALL_BOUND_S = (BUS.retries + 1) * (2 * BUS.timeout_s + 0.01) + BUS.timeout_s + 0.5
PASS = Fault("delay", delay_s=0.0)  # a placeholder that lets one frame through untouched


@pytest.fixture(scope="module")
def rig() -> Iterator[tuple[SimulatorSet, Platform]]:
    with run_simulators(CFG, seed=5) as sims, Platform(CFG.platform, ports=sims) as platform:
        yield sims, platform


@pytest.fixture(autouse=True)
def clean(rig: tuple[SimulatorSet, Platform]) -> Iterator[None]:
    sims, platform = rig
    yield
    sims.relays["trigger"].clear_faults()
    time.sleep(0.06)
    platform.log.drain()


def box(sims: SimulatorSet) -> TriggerSim:
    sim = sims.device("trigger")
    assert isinstance(sim, TriggerSim)
    return sim


def test_fire_counts_and_timestamps(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    before = box(sims).counter
    a = platform.trigger_box.fire()
    b = platform.trigger_box.fire()  # the box is busy reading out: the driver waits
    assert (
        (a.counter, b.counter)
        == (before + 1, before + 2)
        == (box(sims).counter - 1, box(sims).counter)
    )
    assert b.device_time_us > a.device_time_us
    assert b.device_time_us - a.device_time_us >= CFG.simulator.trigger.readout_s * 1e6
    assert platform.trigger_count() == box(sims).counter


# The fire sequence is: status read, coil write, status read. Faults hit the coil write.
@pytest.mark.parametrize(
    ("kind", "direction"),
    [
        ("drop", "response"),  # fired, answer lost: the counter says so, no second fire
        ("corrupt", "response"),
        ("delay", "response"),
        ("duplicate", "response"),
        ("wrong_unit", "response"),
        ("drop", "request"),  # never arrived: resent
        ("corrupt", "request"),  # the box ignores it: resent
        ("duplicate", "request"),  # the second copy meets a busy box
    ],
)
def test_each_fault_fires_exactly_once(
    rig: tuple[SimulatorSet, Platform], kind: str, direction: str
) -> None:
    sims, platform = rig
    before = box(sims).counter
    sims.relays["trigger"].inject(Fault("delay", direction=direction, delay_s=0.0))  # type: ignore[arg-type]
    sims.inject("trigger", kind, direction=direction, delay_s=0.3)
    t0 = time.monotonic()
    fire = platform.trigger_box.fire()
    assert time.monotonic() - t0 < 2 * CALL_BOUND_S
    assert box(sims).counter == before + 1 == fire.counter
    assert sims.relays["trigger"].faults_applied[-1][2] == kind
    coil_writes = [r for r in platform.log.records() if r.function_code == 5]
    resent = direction == "request" and kind in ("drop", "corrupt")
    assert len(coil_writes) == (2 if resent else 1)


def test_unplug_during_fire_fires_once(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    before = box(sims).counter
    sims.relays["trigger"].inject(PASS)
    sims.inject("trigger", "unplug", direction="request", duration_s=0.15)
    fire = platform.trigger_box.fire()
    assert box(sims).counter == before + 1 == fire.counter
    assert "disconnected" in [r.outcome for r in platform.log.records()]


def test_busy_box_is_backed_off(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    before = box(sims).counter
    box(sims).inject_busy(3)
    platform.trigger_box.fire()
    assert box(sims).counter == before + 1
    assert [r.outcome for r in platform.log.records()].count("busy") == 3


def test_dead_line_fails_clearly_and_never_double_fires(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    before = box(sims).counter
    sims.relays["trigger"].inject(PASS)
    sims.inject("trigger", "drop", count=100)
    t0 = time.monotonic()
    with pytest.raises(
        DeviceError, match=r"^trigger \(unit 1\) register 0x0000: no response to function 0x04"
    ):
        platform.trigger_box.fire()
    assert time.monotonic() - t0 < 2 * CALL_BOUND_S
    sims.relays["trigger"].clear_faults()
    assert box(sims).counter <= before + 1


def test_faulty_box_is_reported(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    box(sims).inject_fault(1)
    try:
        with pytest.raises(
            DeviceFaultError,
            match=r"trigger \(unit 1\) register 0x0000: trigger box reports a fault",
        ):
            platform.trigger_box.fire()
    finally:
        box(sims).inject_fault(0)


def test_counter_survives_a_driver_restart(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    platform.trigger_box.fire()
    with Platform(CFG.platform, ports=sims) as again:
        assert again.trigger_count() == box(sims).counter == platform.trigger_count()
