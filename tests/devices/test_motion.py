"""Each motion driver (AGV, lift, rotary axis) against its simulator over real ptys, with faults.

Every fault kind is injected on the wire (or in the device): a single fault must be recovered
from; a persistent one must end in a clear one-line DeviceError within the driver's time bound.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from devices.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceFrameError,
    DeviceTimeoutError,
    ModbusExceptionError,
)
from devices.modbus import DeviceLog, RtuClient
from devices.platform import Platform
from devices.registers import encode_value
from devices.sim.motion import MotionSim
from devices.sim.simulator_set import SimulatorSet, quick_config, run_simulators
from ivmp_core.errors import InputError

CFG = quick_config(time_scale=50.0)
BUS = CFG.platform.buses["agv"]
# One call's worst case (see devices.modbus), plus scheduling slack on a loaded machine.
CALL_BOUND_S = (BUS.retries + 1) * (2 * BUS.timeout_s + 0.01) + BUS.timeout_s + 0.5
BUS_OF = {"agv": "agv", "lift": "platform", "pan": "platform"}
TARGETS = {
    "agv": [
        {"x_mm": 300.0, "y_mm": -50.0, "heading_deg": 2.0},
        {"x_mm": 0.0, "y_mm": 0.0, "heading_deg": 0.0},
    ],
    "lift": [{"height_mm": 700.0}, {"height_mm": 500.0}],
    "pan": [{"angle_deg": 20.0}, {"angle_deg": -5.0}],
}


@pytest.fixture(scope="module")
def rig() -> Iterator[tuple[SimulatorSet, Platform]]:
    with run_simulators(CFG, seed=11) as sims, Platform(CFG.platform, ports=sims) as platform:
        yield sims, platform


@pytest.fixture(autouse=True)
def clean(rig: tuple[SimulatorSet, Platform]) -> Iterator[None]:
    sims, platform = rig
    platform.log.drain()
    yield
    for relay in sims.relays.values():
        relay.clear_faults()
    time.sleep(0.06)  # let late answers arrive and be flushed by the next request
    platform.log.drain()


def outcomes(log: DeviceLog) -> list[str]:
    return [r.outcome for r in log.records()]


def move_and_wait(platform: Platform, name: str, target: dict[str, float]) -> None:
    driver = platform.motion[name]
    driver.command_move(target)
    deadline = time.monotonic() + 10.0
    while not driver.settled(st := driver.status()):
        assert time.monotonic() < deadline, f"{name} never settled: {st}"
        time.sleep(0.002)


SINGLE_FAULTS = [
    ("drop", "response", {"timeout"}),
    ("corrupt", "response", {"crc_error", "timeout"}),
    # Delays: 0.08 s (usually "late") and 0.12 s (usually resent, the late answer absorbed).
    # Not classified: a GIL stall after sending legitimately moves the timeout window.
    ("delay", "response", set()),
    ("delay_long", "response", set()),
    ("duplicate", "response", set()),
    ("wrong_unit", "response", {"wrong_unit"}),
    ("drop", "request", {"timeout"}),
    ("corrupt", "request", {"timeout"}),
    ("duplicate", "request", set()),
]


@pytest.mark.parametrize("name", ["agv", "lift", "pan"])
@pytest.mark.parametrize(("kind", "direction", "seen"), SINGLE_FAULTS)
def test_single_fault_is_recovered(
    rig: tuple[SimulatorSet, Platform], name: str, kind: str, direction: str, seen: set[str]
) -> None:
    sims, platform = rig
    driver = platform.motion[name]
    delay_s = 0.12 if kind == "delay_long" else 0.08
    kind = kind.removesuffix("_long")
    sims.inject(BUS_OF[name], kind, direction=direction, delay_s=delay_s)
    t0 = time.monotonic()
    status = driver.status()
    assert time.monotonic() - t0 < CALL_BOUND_S
    assert set(status.positions) == set(driver.coords)
    got = outcomes(platform.log)
    assert got[-1] in ("ok", "late")
    if seen:
        assert got[0] in seen, got
    # The write path under the same fault: a speed write lands exactly once in effect.
    speed_name, speed_reg = next(iter(driver.map.speeds.items()))
    client = platform.buses[BUS_OF[name]]
    value = speed_reg.max / 2 if speed_reg.max else 1.0
    words = encode_value(speed_reg, value, driver.map.word_order)
    sims.inject(BUS_OF[name], kind, direction=direction, delay_s=delay_s)
    t0 = time.monotonic()
    client.write_registers(name, driver.unit, speed_reg.address, words)
    assert time.monotonic() - t0 < CALL_BOUND_S
    assert client.read_registers(name, driver.unit, speed_reg.address, len(words)) == words, (
        speed_name
    )


@pytest.mark.parametrize("name", ["agv", "pan"])
def test_unplug_replug_is_recovered(rig: tuple[SimulatorSet, Platform], name: str) -> None:
    sims, platform = rig
    driver = platform.motion[name]
    sims.unplug(BUS_OF[name], 0.2)
    status = driver.status()
    assert status.positions
    assert "disconnected" in outcomes(platform.log)
    move_and_wait(platform, name, TARGETS[name][0])


@pytest.mark.parametrize("absorbed", [False, True])
def test_late_answers_are_used_or_absorbed_never_shifted(
    rig: tuple[SimulatorSet, Platform], absorbed: bool
) -> None:
    sims, _ = rig
    log = DeviceLog()
    client = RtuClient("agv", BUS.model_copy(update={"port": sims["agv"], "timeout_s": 0.2}), log)
    try:
        speeds = client.read_registers("agv", 1, 0x0110, 2)
        target_x = client.read_registers("agv", 1, 0x0100, 2)
        assert speeds != target_x
        log.drain()
        # Timeout 0.2 s: an answer 0.2-0.4 s late is taken as "late"; one later than that
        # comes after the resend and must be absorbed, not taken for the next answer.
        if absorbed:
            # 1st answer 0.5 s late (after the resend), the resend's answer on time, and the
            # next read's answer slow enough that the late copy would land in its window.
            for delay_s in (0.5, 0.0, 0.25):
                sims.inject("agv", "delay", delay_s=delay_s)
        else:
            sims.inject("agv", "delay", delay_s=0.3)
        assert client.read_registers("agv", 1, 0x0100, 2) == target_x
        assert [r.outcome for r in log.records()] == (["timeout", "ok"] if absorbed else ["late"])
        # The next read has the same shape (FC03, 2 registers): it must get its own answer,
        # not the late copy of the previous one.
        assert client.read_registers("agv", 1, 0x0110, 2) == speeds
    finally:
        client.close()


def test_duplicate_answer_is_consumed_with_its_exchange(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    sims.inject("agv", "duplicate", direction="response")
    platform.motion["agv"].status()
    record = platform.log.records()[-1]
    assert record.outcome == "ok"
    half = len(record.response_hex) // 2
    assert record.response_hex[:half] == record.response_hex[half:]


@pytest.mark.parametrize(
    ("kind", "error", "message"),
    [
        (
            "drop",
            DeviceTimeoutError,
            r"agv \(unit 1\) register 0x0200: no response to function 0x04 after 4 attempts",
        ),
        ("corrupt", (DeviceFrameError, DeviceTimeoutError), r"agv \(unit 1\) register 0x0200: "),
        (
            "wrong_unit",
            DeviceFrameError,
            r"agv \(unit 1\) register 0x0200: function 0x04: last answer wrong_unit",
        ),
        ("delay", DeviceTimeoutError, r"no response to function 0x04 after 4 attempts"),
    ],
)
def test_persistent_fault_fails_clearly_within_bound(
    rig: tuple[SimulatorSet, Platform], kind: str, error: type | tuple[type, ...], message: str
) -> None:
    sims, platform = rig
    sims.inject("agv", kind, count=BUS.retries + 1, delay_s=1.0)
    t0 = time.monotonic()
    with pytest.raises(error, match=message) as info:
        platform.motion["agv"].status()
    assert time.monotonic() - t0 < CALL_BOUND_S
    assert "\n" not in str(info.value)
    assert len(platform.log.records()) == BUS.retries + 1
    if kind == "delay":
        time.sleep(1.0)  # the late answers arrive and are flushed by the next request
    assert platform.motion["agv"].status().positions


def test_adapter_gone_for_good_fails_clearly(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    bound = BUS.reconnect_attempts * BUS.reconnect_delay_s + CALL_BOUND_S
    sims.unplug("agv", 1.0)
    t0 = time.monotonic()
    with pytest.raises(
        DeviceDisconnectedError, match=r"bus 'agv' port .* cannot be opened after 26 attempts"
    ):
        platform.motion["agv"].status()
    assert time.monotonic() - t0 < bound
    time.sleep(max(1.0 - (time.monotonic() - t0), 0.0) + 0.1)
    assert platform.motion["agv"].status().positions  # back once replugged


def test_busy_device_is_backed_off(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    sim = sims.device("pan")
    assert isinstance(sim, MotionSim)
    sim.inject_busy(3)
    move_and_wait(platform, "pan", {"angle_deg": 12.0})
    assert outcomes(platform.log).count("busy") == 3
    sim.inject_busy(10_000)
    t0 = time.monotonic()
    with pytest.raises(
        DeviceBusyError,
        match=r"pan \(unit 2\) register 0x0010: .* exception 06 \(server device busy\)",
    ):
        platform.motion["pan"].command_move({"angle_deg": 14.0})
    assert time.monotonic() - t0 < BUS.busy_max_wait_s + CALL_BOUND_S
    sim.inject_busy(-sim._busy_injections)


def test_exception_responses_are_mapped(rig: tuple[SimulatorSet, Platform]) -> None:
    _, platform = rig
    client = platform.buses["platform"]
    with pytest.raises(
        ModbusExceptionError,
        match=r"tilt \(unit 3\) register 0x0012: function 0x06 refused with exception 03 \(illegal data value\)",
    ):
        client.write_registers("tilt", 3, 0x0012, [0])  # 0 deg/s is below the 0.05 minimum
    with pytest.raises(
        ModbusExceptionError,
        match=r"register 0x0500: function 0x04 refused with exception 02 \(illegal data address\)",
    ):
        client.read_registers("tilt", 3, 0x0500, 2, "input")
    assert outcomes(platform.log) == ["exception_03", "exception_02"]  # never retried


def test_targets_outside_travel_are_input_errors(rig: tuple[SimulatorSet, Platform]) -> None:
    _, platform = rig
    with pytest.raises(
        InputError, match=r"lift.height_mm = 3000 is outside the travel range \[450.0, 2500.0\]"
    ):
        platform.motion["lift"].command_move({"height_mm": 3000.0})
    with pytest.raises(InputError, match="target needs exactly"):
        platform.motion["pan"].command_move({"x_mm": 1.0})
    assert not platform.log.records()


def test_readback_and_truth_are_within_spec(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    spec = CFG.simulator.devices
    for name, targets in TARGETS.items():
        move_and_wait(platform, name, targets[0])
        readback = platform.motion[name].status().positions
        sim = sims.device(name)
        assert isinstance(sim, MotionSim)
        truth = sim.true_position()
        for coord, target in targets[0].items():
            acc, noise = spec[name].accuracy[coord], spec[name].noise[coord]
            assert abs(truth[coord] - target) <= acc
            assert abs(readback[coord] - truth[coord]) <= 3 * noise + 0.01 + 1e-9
