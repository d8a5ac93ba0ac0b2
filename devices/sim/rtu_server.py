"""Modbus RTU responder: the simulators' end of the serial line.

A thread reads the line with pyserial (whatever is waiting, never a fixed-size read that would
sit out its timeout), finds frames with pymodbus's `FramerRTU`, and answers with pymodbus
response PDUs built from a device model (`devices.sim.devices`). Like a real RS-485 device it
stays silent on a frame with a bad CRC or for a unit id it does not host, executes broadcasts
(unit 0) without answering, and answers unsupported requests with Modbus exception responses.
"""

from __future__ import annotations

import termios
import threading
import time
from collections.abc import Mapping
from typing import Protocol

import serial
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.bit_message import ReadCoilsResponse, WriteSingleCoilResponse
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersResponse,
    ReadInputRegistersResponse,
    WriteMultipleRegistersResponse,
    WriteSingleRegisterResponse,
)

from devices.sim.devices import ILLEGAL_FUNCTION, ILLEGAL_VALUE, ModbusReject


class SimDevice(Protocol):
    def read(self, table: str, address: int, count: int) -> list[int]: ...
    def write(self, address: int, values: list[int]) -> None: ...
    def read_coils(self, address: int, count: int) -> list[bool]: ...
    def write_coil(self, address: int, value: bool) -> None: ...


def split_frame(framer: FramerRTU, buf: bytes) -> tuple[int, int, bytes]:
    """(bytes consumed, unit id, PDU bytes) of the first frame in `buf`.

    Consumed 0 means "incomplete, read more"; empty PDU bytes with consumed > 0 means garbage
    (bad CRC). Unlike `FramerRTU.decode`, bytes after the frame are left for the next call.
    """
    used, dev_id, _, body = framer.decode(buf)
    if not used or not body:
        return used, dev_id, body
    start = buf.find(bytes([dev_id]) + body)
    return (start + len(body) + 3 if start >= 0 else used), dev_id, body


class RtuResponder:
    """Answers Modbus RTU requests on `port` for the units in `devices`."""

    def __init__(
        self,
        name: str,
        port: str,
        devices: Mapping[int, SimDevice],
        baudrate: int = 115200,
        bits_per_char: int = 10,
        latency_s: float = 0.001,
    ) -> None:
        self.name, self.devices, self.latency_s = name, dict(devices), latency_s
        self._serial = serial.serial_for_url(port, baudrate=baudrate, timeout=0.02)
        self._gap_s = max(3.5 * bits_per_char / baudrate, 0.00175)
        self._framer = FramerRTU(DecodePDU(is_server=True))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"rtu-{name}", daemon=True)
        self.requests = 0
        self.ignored = 0

    def start(self) -> RtuResponder:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        try:
            self._serial.close()
        except (serial.SerialException, OSError, termios.error):
            pass

    def _run(self) -> None:
        ser = self._serial
        buf = b""
        last_rx = time.monotonic()
        while not self._stop.is_set():
            try:
                chunk = ser.read(1)
                if chunk and ser.in_waiting:
                    chunk += ser.read(ser.in_waiting)
            except (serial.SerialException, OSError, termios.error):
                time.sleep(0.01)
                continue
            now = time.monotonic()
            if chunk:
                buf += chunk
                last_rx = now
            elif buf and now - last_rx > self._gap_s:
                buf = b""  # a fragment followed by silence: RTU says discard it
                self.ignored += 1
            while buf:
                used, unit, body = split_frame(self._framer, buf)
                if not used:
                    break
                buf = buf[used:]
                if not body or (unit != 0 and unit not in self.devices):
                    self.ignored += 1  # bad CRC or another unit's frame: stay silent
                    continue
                self._handle(unit, body)

    def _handle(self, unit: int, body: bytes) -> None:
        request = self._framer.decoder.decode(body)
        self.requests += 1
        if request is None:
            return
        targets = list(self.devices.items()) if unit == 0 else [(unit, self.devices[unit])]
        for dev_unit, device in targets:
            try:
                response = self._execute(device, request)
            except ModbusReject as exc:
                response = ExceptionResponse(request.function_code, exc.code)
            if unit == 0:
                continue  # broadcasts are never answered
            response.dev_id = dev_unit
            if self.latency_s:
                time.sleep(self.latency_s)
            try:
                self._serial.write(self._framer.buildFrame(response))
                self._serial.flush()
            except (serial.SerialException, OSError, termios.error):
                pass

    @staticmethod
    def _execute(device: SimDevice, req: ModbusPDU) -> ModbusPDU:
        fc = req.function_code
        if fc in (3, 4):
            values = device.read("holding" if fc == 3 else "input", req.address, req.count)
            cls = ReadHoldingRegistersResponse if fc == 3 else ReadInputRegistersResponse
            return cls(registers=values)
        if fc == 6:
            device.write(req.address, list(req.registers))
            return WriteSingleRegisterResponse(address=req.address, registers=list(req.registers))
        if fc == 16:
            if len(req.registers) != req.count:
                raise ModbusReject(ILLEGAL_VALUE)
            device.write(req.address, list(req.registers))
            return WriteMultipleRegistersResponse(address=req.address, count=req.count)
        if fc == 1:
            return ReadCoilsResponse(bits=device.read_coils(req.address, req.count))
        if fc == 5:
            device.write_coil(req.address, bool(req.bits[0]))
            return WriteSingleCoilResponse(address=req.address, bits=[bool(req.bits[0])])
        raise ModbusReject(ILLEGAL_FUNCTION)
