"""The pty relay: wire time at the configured baud rate, and each fault kind on real ptys."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadHoldingRegistersResponse,
    WriteMultipleRegistersRequest,
)

from devices.config import BusParams
from devices.sim.config import RelayParams
from devices.sim.relay import PtyRelay

FRAMER = FramerRTU(DecodePDU(is_server=False))
REQUEST = FRAMER.buildFrame(ReadHoldingRegistersRequest(address=0x10, count=2, dev_id=3))
RESPONSE = FRAMER.buildFrame(ReadHoldingRegistersResponse(registers=[7, 8], dev_id=3))


@pytest.fixture
def wire(tmp_path: Path) -> Iterator[tuple[PtyRelay, serial.Serial, serial.Serial]]:
    relay = PtyRelay("t", tmp_path / "t", BusParams(baudrate=115200), RelayParams()).start()
    driver = serial.serial_for_url(relay.port, timeout=0.3)
    device = serial.serial_for_url(relay.device_port, timeout=0.3)
    yield relay, driver, device
    driver.close()
    device.close()
    relay.stop()


def receive(port: serial.Serial, within_s: float) -> bytes:
    data, deadline = b"", time.monotonic() + within_s
    while time.monotonic() < deadline:
        port.timeout = max(deadline - time.monotonic(), 0.001)
        data += port.read(max(1, port.in_waiting))
    return data


def test_wire_time_follows_the_baud_rate(tmp_path: Path) -> None:
    bus = BusParams(baudrate=9600)
    relay = PtyRelay("slow", tmp_path / "slow", bus, RelayParams()).start()
    try:
        frame = FRAMER.buildFrame(
            WriteMultipleRegistersRequest(address=0, registers=list(range(50)), dev_id=1)
        )
        with (
            serial.serial_for_url(relay.port) as a,
            serial.serial_for_url(relay.device_port, timeout=1) as b,
        ):
            t0 = time.monotonic()
            a.write(frame)
            got = b.read(len(frame))
            elapsed = time.monotonic() - t0
        expected = len(frame) * 10 / 9600  # 109 bytes: 113.5 ms
        assert got == frame
        # The lower bound is the pacing; the upper one only catches gross over-pacing (a
        # loaded 2-core CI machine adds up to ~0.1 s of scheduling delay to one read).
        assert expected <= elapsed < expected + 0.25
    finally:
        relay.stop()


def test_clean_relay_passes_frames_both_ways(
    wire: tuple[PtyRelay, serial.Serial, serial.Serial],
) -> None:
    relay, driver, device = wire
    driver.write(REQUEST)
    assert receive(device, 0.05) == REQUEST
    device.write(REQUEST)
    assert receive(driver, 0.05) == REQUEST


def test_drop(wire: tuple[PtyRelay, serial.Serial, serial.Serial]) -> None:
    relay, driver, device = wire
    relay.inject("drop", direction="request")
    driver.write(REQUEST)
    assert receive(device, 0.1) == b""
    driver.write(REQUEST)
    assert receive(device, 0.05) == REQUEST


def test_corrupt_flips_one_bit(wire: tuple[PtyRelay, serial.Serial, serial.Serial]) -> None:
    relay, driver, device = wire
    relay.inject("corrupt", direction="request")
    driver.write(REQUEST)
    got = receive(device, 0.05)
    diff = [a ^ b for a, b in zip(got, REQUEST, strict=True)]
    assert sum(bin(d).count("1") for d in diff) == 1


def test_delay(wire: tuple[PtyRelay, serial.Serial, serial.Serial]) -> None:
    relay, driver, device = wire
    relay.inject("delay", direction="response", delay_s=0.3)
    t0 = time.monotonic()
    device.write(REQUEST)
    assert receive(driver, 0.15) == b""
    assert receive(driver, 0.6) == REQUEST
    assert time.monotonic() - t0 >= 0.3


def test_duplicate(wire: tuple[PtyRelay, serial.Serial, serial.Serial]) -> None:
    relay, driver, device = wire
    relay.inject("duplicate", direction="response")
    device.write(REQUEST)
    assert receive(driver, 0.05) == REQUEST + REQUEST


def test_wrong_unit_keeps_a_valid_crc(wire: tuple[PtyRelay, serial.Serial, serial.Serial]) -> None:
    relay, driver, device = wire
    relay.inject("wrong_unit", direction="response")
    device.write(RESPONSE)
    got = receive(driver, 0.05)
    used, unit, _, pdu = FRAMER.decode(got)
    assert pdu and unit == 4 and got[1:-2] == RESPONSE[1:-2]


def test_unplug_and_replug_behind_the_same_path(
    wire: tuple[PtyRelay, serial.Serial, serial.Serial],
) -> None:
    relay, driver, device = wire
    old_target = os.readlink(relay.port)
    relay.unplug(0.15)
    with pytest.raises((serial.SerialException, OSError)):
        driver.write(REQUEST)
        driver.read(1)
    assert not os.path.lexists(relay.port)
    time.sleep(0.25)
    assert os.path.exists(relay.port)
    with serial.serial_for_url(relay.port, timeout=0.3) as again:
        again.write(REQUEST)
        assert receive(device, 0.05) == REQUEST
    assert isinstance(old_target, str)
