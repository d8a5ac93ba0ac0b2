"""The simulators' RTU responder behaves like an RS-485 device on a real pty."""

from __future__ import annotations

import os
import pty
import time
import tty
from collections.abc import Iterator

import pytest
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadHoldingRegistersResponse,
    ReadWriteMultipleRegistersRequest,
    WriteSingleRegisterRequest,
)

from devices.sim.devices import ILLEGAL_ADDRESS, ModbusReject
from devices.sim.rtu_server import RtuResponder

CLIENT = FramerRTU(DecodePDU(is_server=False))


class Store:
    def __init__(self) -> None:
        self.regs = {a: 100 + a for a in range(10)}

    def read(self, table: str, address: int, count: int) -> list[int]:
        if any(a not in self.regs for a in range(address, address + count)):
            raise ModbusReject(ILLEGAL_ADDRESS)
        return [self.regs[a] for a in range(address, address + count)]

    def write(self, address: int, values: list[int]) -> None:
        for i, v in enumerate(values):
            self.regs[address + i] = v

    def read_coils(self, address: int, count: int) -> list[bool]:
        raise ModbusReject(1)

    def write_coil(self, address: int, value: bool) -> None:
        raise ModbusReject(1)


@pytest.fixture
def line() -> Iterator[tuple[int, dict[int, Store]]]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    stores = {1: Store(), 2: Store()}
    responder = RtuResponder("t", os.ttyname(slave), stores, latency_s=0.0).start()
    yield master, stores
    responder.stop()
    os.close(master)
    os.close(slave)


def ask(master: int, frame: bytes, wait_s: float = 0.08) -> bytes:
    os.write(master, frame)
    time.sleep(wait_s)
    try:
        return os.read(master, 4096)
    except BlockingIOError:
        return b""


def answer(raw: bytes) -> ModbusPDU | None:
    _, unit, _, body = CLIENT.decode(raw)
    pdu = CLIENT.decoder.decode(body) if body else None
    if pdu is not None:
        pdu.dev_id = unit
    return pdu


def test_read_is_answered_by_the_addressed_unit(line: tuple[int, dict[int, Store]]) -> None:
    master, _ = line
    pdu = answer(
        ask(master, CLIENT.buildFrame(ReadHoldingRegistersRequest(address=2, count=3, dev_id=2)))
    )
    assert isinstance(pdu, ReadHoldingRegistersResponse)
    assert pdu.dev_id == 2 and list(pdu.registers) == [102, 103, 104]


def test_silent_on_bad_crc_and_on_foreign_unit(line: tuple[int, dict[int, Store]]) -> None:
    master, _ = line
    frame = bytearray(CLIENT.buildFrame(ReadHoldingRegistersRequest(address=0, count=1, dev_id=1)))
    frame[-1] ^= 0xFF
    assert ask(master, bytes(frame)) == b""
    foreign = CLIENT.buildFrame(ReadHoldingRegistersRequest(address=0, count=1, dev_id=9))
    assert ask(master, foreign) == b""
    # ...and still answers the next good frame.
    ok = CLIENT.buildFrame(ReadHoldingRegistersRequest(address=0, count=1, dev_id=1))
    assert isinstance(answer(ask(master, ok)), ReadHoldingRegistersResponse)


def test_broadcast_is_executed_without_answer(line: tuple[int, dict[int, Store]]) -> None:
    master, stores = line
    frame = CLIENT.buildFrame(WriteSingleRegisterRequest(address=4, registers=[7], dev_id=0))
    assert ask(master, frame) == b""
    assert stores[1].regs[4] == 7 and stores[2].regs[4] == 7


def test_exception_responses(line: tuple[int, dict[int, Store]]) -> None:
    master, _ = line
    bad_addr = CLIENT.buildFrame(ReadHoldingRegistersRequest(address=50, count=2, dev_id=1))
    pdu = answer(ask(master, bad_addr))
    assert (
        isinstance(pdu, ExceptionResponse) and pdu.exception_code == 2 and pdu.function_code == 0x83
    )
    unsupported = CLIENT.buildFrame(
        ReadWriteMultipleRegistersRequest(
            read_address=0, read_count=1, write_address=0, write_registers=[1], dev_id=1
        )
    )
    pdu = answer(ask(master, unsupported))
    assert isinstance(pdu, ExceptionResponse) and pdu.exception_code == 1


def test_back_to_back_requests_are_both_answered(line: tuple[int, dict[int, Store]]) -> None:
    master, _ = line
    a = CLIENT.buildFrame(ReadHoldingRegistersRequest(address=0, count=1, dev_id=1))
    b = CLIENT.buildFrame(ReadHoldingRegistersRequest(address=1, count=1, dev_id=2))
    raw = ask(master, a + b)
    first = CLIENT.buildFrame(ReadHoldingRegistersResponse(registers=[100], dev_id=1))
    second = CLIENT.buildFrame(ReadHoldingRegistersResponse(registers=[101], dev_id=2))
    assert raw == first + second


def test_fragment_followed_by_silence_is_discarded(line: tuple[int, dict[int, Store]]) -> None:
    master, _ = line
    good = CLIENT.buildFrame(ReadHoldingRegistersRequest(address=0, count=1, dev_id=1))
    assert ask(master, good[:5], wait_s=0.05) == b""
    assert isinstance(answer(ask(master, good)), ReadHoldingRegistersResponse)
