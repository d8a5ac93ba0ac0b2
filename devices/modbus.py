"""Modbus RTU master on one serial line: framing, retries, back-off, reconnects, exchange log.

Framing (ADU layout, CRC-16, frame length detection) and the PDU classes come from pymodbus
(`pymodbus.framer.FramerRTU`, `pymodbus.pdu.*`), the same classes the simulators use to answer,
so both ends share one implementation of the specification. The transaction loop is ours:
pymodbus's own clients hide the per-attempt outcome we must log and decide on (CRC error vs
foreign unit vs silence), and RTU has no transaction id, so a late or duplicated answer must be
recognised by its unit, function code and echo.

After a timeout the master listens one more `timeout_s` before resending (a late answer is
accepted as "late"), and after a successful resend it absorbs answers for one more `timeout_s`,
so an answer up to ~3 x timeout_s late is never read as the answer to a later request. (Later
than that, it can only be taken for the next identical read if it lands after that read's
input flush: RTU carries no transaction id.)

Worst-case time of one call, the bound the tests check:
  (retries + 1) * (2 * timeout_s + frame wire time) + timeout_s + busy_max_wait_s
  + reconnect_attempts * reconnect_delay_s.

Framing, retries, back-off, reconnects and the exchange log act on one serial line's state and
are one protocol; the module stays whole at ~400 lines (reading and writing quantities of a
register map is `register_io`).
"""

from __future__ import annotations

import termios
import threading
import time
from dataclasses import asdict, dataclass

import pandas as pd
import serial
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.bit_message import ReadCoilsRequest, WriteSingleCoilRequest
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadInputRegistersRequest,
    WriteMultipleRegistersRequest,
    WriteSingleRegisterRequest,
)

from devices.config import BusParams
from devices.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceFrameError,
    DeviceTimeoutError,
    ModbusExceptionError,
)

# What an unplugged adapter raises: pyserial wraps most OS errors, but termios calls (flushes)
# raise termios.error, which is not an OSError.
PORT_ERRORS = (serial.SerialException, OSError, termios.error)
BUSY = 6


@dataclass(frozen=True)
class ExchangeRecord:
    """One request/response attempt on a bus (a row of the device log)."""

    t_ns: int
    bus: str
    device: str
    unit: int
    function_code: int
    address: int
    count: int
    attempt: int
    request_hex: str
    response_hex: str
    duration_ns: int
    outcome: str


class DeviceLog:
    """Append-only, thread-safe list of `ExchangeRecord`s shared by every bus of a platform.

    `to_frame()` gives the Parquet-ready table: t_ns int64 (wall clock, ns since the epoch, at
    request start), bus/device str, unit/function_code/address/count/attempt int64,
    request_hex/response_hex str (space-free hex of the raw bytes on the wire), duration_ns
    int64, outcome str (ok, late, timeout, crc_error, wrong_unit, mismatch, busy, exception_NN,
    disconnected, broadcast).
    """

    COLUMNS = tuple(ExchangeRecord.__dataclass_fields__)

    def __init__(self) -> None:
        self._records: list[ExchangeRecord] = []
        self._lock = threading.Lock()

    def append(self, record: ExchangeRecord) -> None:
        with self._lock:
            self._records.append(record)

    def records(self) -> list[ExchangeRecord]:
        with self._lock:
            return list(self._records)

    def drain(self) -> list[ExchangeRecord]:
        """Return and forget the records so far (for writing the log station by station)."""
        with self._lock:
            out, self._records = self._records, []
        return out

    def __len__(self) -> int:
        return len(self._records)

    @staticmethod
    def to_frame(records: list[ExchangeRecord]) -> pd.DataFrame:
        frame = pd.DataFrame([asdict(r) for r in records], columns=list(DeviceLog.COLUMNS))
        ints = ["t_ns", "unit", "function_code", "address", "count", "attempt", "duration_ns"]
        return frame.astype({c: "int64" for c in ints})


class RtuClient:
    """Synchronous Modbus RTU master on one pyserial URL (`/dev/ttyUSB0`, pty path, `socket://`).

    One request is outstanding at a time (the RTU rule); a lock makes the client safe to share
    between threads. `device` names are only used for log rows and error messages.
    """

    def __init__(self, name: str, params: BusParams, log: DeviceLog | None = None) -> None:
        if not params.port:
            raise DeviceDisconnectedError(name, None, "no serial port configured for this bus")
        self.name = name
        self.params = params
        self.log = log if log is not None else DeviceLog()
        self._framer = FramerRTU(DecodePDU(is_server=False))
        self._lock = threading.RLock()
        self._serial: serial.Serial | None = None
        self._char_s = params.bits_per_char / params.baudrate
        # RTU inter-frame silence: 3.5 characters, but at least 1.75 ms above 19200 baud.
        self._gap_s = max(3.5 * self._char_s, 0.00175)
        self._open(name)

    # -- port handling -------------------------------------------------------------------
    def _open(self, device: str) -> None:
        p = self.params
        last = ""
        for attempt in range(p.reconnect_attempts + 1):
            try:
                self._serial = serial.serial_for_url(
                    p.port,
                    baudrate=p.baudrate,
                    bytesize=p.bytesize,
                    parity=p.parity,
                    stopbits=p.stopbits,
                    timeout=p.timeout_s,
                    write_timeout=max(1.0, 10 * p.timeout_s),
                )
                return
            except PORT_ERRORS as exc:
                last = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                if attempt < p.reconnect_attempts:
                    time.sleep(p.reconnect_delay_s)
        raise DeviceDisconnectedError(
            device,
            None,
            f"bus {self.name!r} port {p.port} cannot be opened after "
            f"{p.reconnect_attempts + 1} attempts ({last})",
        )

    def _drop_port(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except PORT_ERRORS:
                pass
        self._serial = None

    def close(self) -> None:
        with self._lock:
            self._drop_port()

    # -- public requests -----------------------------------------------------------------
    def read_registers(
        self, device: str, unit: int, address: int, count: int, table: str = "holding"
    ) -> list[int]:
        cls = ReadHoldingRegistersRequest if table == "holding" else ReadInputRegistersRequest
        pdu = self._transact(device, unit, cls(address=address, count=count, dev_id=unit))
        if len(pdu.registers) != count:
            raise DeviceFrameError(
                device, unit, f"asked {count} registers, got {len(pdu.registers)}", address
            )
        return list(pdu.registers)

    def write_registers(self, device: str, unit: int, address: int, values: list[int]) -> None:
        if len(values) == 1:
            req: ModbusPDU = WriteSingleRegisterRequest(
                address=address, registers=values, dev_id=unit
            )
        else:
            req = WriteMultipleRegistersRequest(address=address, registers=values, dev_id=unit)
        self._transact(device, unit, req)

    def read_coils(self, device: str, unit: int, address: int, count: int) -> list[bool]:
        pdu = self._transact(
            device, unit, ReadCoilsRequest(address=address, count=count, dev_id=unit)
        )
        return [bool(b) for b in pdu.bits[:count]]

    def write_coil(
        self, device: str, unit: int, address: int, value: bool, retries: int | None = None
    ) -> None:
        req = WriteSingleCoilRequest(address=address, bits=[value], dev_id=unit)
        self._transact(device, unit, req, retries=retries)

    # -- the transaction loop ------------------------------------------------------------
    def _transact(
        self, device: str, unit: int, request: ModbusPDU, retries: int | None = None
    ) -> ModbusPDU:
        frame = self._framer.buildFrame(request)
        fc = request.function_code
        retries = self.params.retries if retries is None else retries
        with self._lock:
            attempt = 0
            busy_waited = 0.0
            backoff = self.params.busy_backoff_s
            outcome = "timeout"
            timed_out = False
            while True:
                outcome, pdu = self._attempt(device, unit, request, frame, attempt, timed_out)
                if outcome in ("ok", "late") and pdu is not None:
                    return pdu
                timed_out = timed_out or outcome == "timeout"
                if outcome == "busy":
                    if busy_waited >= self.params.busy_max_wait_s:
                        raise DeviceBusyError(device, unit, fc, BUSY, request.address)
                    time.sleep(backoff)
                    busy_waited += backoff
                    backoff = min(2 * backoff, 0.5)
                    continue
                if outcome.startswith("exception_") and pdu is not None:
                    raise ModbusExceptionError(
                        device, unit, fc, pdu.exception_code, request.address
                    )
                attempt += 1
                if attempt > retries:
                    break
            tries = f"after {retries + 1} attempt{'s' if retries else ''}"
            if outcome == "timeout":
                raise DeviceTimeoutError(
                    device, unit, f"no response to function 0x{fc:02X} {tries}", request.address
                )
            if outcome == "disconnected":
                raise DeviceDisconnectedError(device, unit, f"bus {self.name!r} port lost {tries}")
            raise DeviceFrameError(
                device, unit, f"function 0x{fc:02X}: last answer {outcome} {tries}", request.address
            )

    def _attempt(
        self,
        device: str,
        unit: int,
        request: ModbusPDU,
        frame: bytes,
        attempt: int,
        absorb_late: bool = False,
    ) -> tuple[str, ModbusPDU | None]:
        t_ns = time.time_ns()
        t0 = time.perf_counter()
        received = b""
        outcome, pdu = "timeout", None
        try:
            if self._serial is None:
                self._open(device)
            assert self._serial is not None
            ser = self._serial
            ser.reset_input_buffer()  # a late or duplicated answer to an earlier request
            ser.write(frame)
            ser.flush()
            if request.dev_id == 0:
                outcome = "broadcast"
                time.sleep(self._gap_s + len(frame) * self._char_s)
            else:
                wait_s = self.params.timeout_s + len(frame) * self._char_s
                outcome, pdu, received = self._receive(ser, unit, request, frame, wait_s)
                if outcome == "timeout":
                    # Listen once more before resending: a slow device's answer is still the
                    # answer, and must not be mistaken later for the answer to the resent copy.
                    late, pdu, more = self._receive(
                        ser, unit, request, frame, self.params.timeout_s
                    )
                    received += more
                    outcome = "late" if late == "ok" else late
                if outcome in ("ok", "late") and absorb_late:
                    # An earlier copy of this request timed out: its answer may still come.
                    received += self._absorb(ser, self.params.timeout_s)
        except PORT_ERRORS:
            outcome = "disconnected"
            self._drop_port()
        except DeviceDisconnectedError:
            self._log(t_ns, t0, device, unit, request, frame, attempt, received, "disconnected")
            raise
        self._log(t_ns, t0, device, unit, request, frame, attempt, received, outcome)
        if outcome in ("crc_error", "mismatch", "wrong_unit"):
            time.sleep(self._gap_s)  # let the line fall silent before the retry
        return outcome, pdu

    def _log(
        self,
        t_ns: int,
        t0: float,
        device: str,
        unit: int,
        request: ModbusPDU,
        frame: bytes,
        attempt: int,
        received: bytes,
        outcome: str,
    ) -> None:
        self.log.append(
            ExchangeRecord(
                t_ns=t_ns,
                bus=self.name,
                device=device,
                unit=unit,
                function_code=request.function_code,
                address=request.address,
                count=request.count,
                attempt=attempt,
                request_hex=frame.hex(),
                response_hex=received.hex(),
                duration_ns=int((time.perf_counter() - t0) * 1e9),
                outcome=outcome,
            )
        )

    def _receive(
        self, ser: serial.Serial, unit: int, request: ModbusPDU, frame: bytes, wait_s: float
    ) -> tuple[str, ModbusPDU | None, bytes]:
        deadline = time.monotonic() + wait_s
        buf = b""
        received = b""
        outcome = "timeout"
        fc = request.function_code
        while (left := deadline - time.monotonic()) > 0:
            ser.timeout = left
            chunk = ser.read(1)
            if not chunk:
                break
            chunk += ser.read(ser.in_waiting) if ser.in_waiting else b""
            buf += chunk
            received += chunk
            if fc not in (5, 6) and frame.startswith(buf):
                # A local echo of our own request (RS-485 adapters without echo suppression);
                # FC05/FC06 answers are echoes by definition, so those are taken as answers.
                if buf == frame:
                    buf = b""
                continue
            used, dev_id, _, body = self._framer.decode(buf)
            if not used:
                continue  # frame incomplete
            buf = buf[used:] if used < len(buf) else b""
            if not body:
                return "crc_error", None, received
            if dev_id != unit:
                outcome = "wrong_unit"  # not ours (a late answer from another unit): keep listening
                continue
            pdu = self._framer.decoder.decode(body)
            if pdu is None:
                return "crc_error", None, received
            if isinstance(pdu, ExceptionResponse) and pdu.function_code == fc | 0x80:
                code = pdu.exception_code
                return ("busy" if code == BUSY else f"exception_{code:02d}"), pdu, received
            if pdu.function_code != fc or not _echo_matches(request, pdu):
                outcome = "mismatch"  # a stale answer to an earlier request
                continue
            return "ok", pdu, received + self._drain_until_silent(ser)
        return outcome, None, received

    @staticmethod
    def _absorb(ser: serial.Serial, wait_s: float) -> bytes:
        extra, deadline = b"", time.monotonic() + wait_s
        while (left := deadline - time.monotonic()) > 0:
            ser.timeout = left
            extra += ser.read(max(1, ser.in_waiting))
        return extra

    def _drain_until_silent(self, ser: serial.Serial) -> bytes:
        # RTU frames end with 3.5 characters of silence; anything arriving before that (a
        # duplicated answer) belongs to this exchange and must not be read as the next answer.
        extra = b""
        ser.timeout = self._gap_s
        while chunk := ser.read(max(1, ser.in_waiting)):
            extra += chunk
        return extra


def _echo_matches(request: ModbusPDU, response: ModbusPDU) -> bool:
    """Write responses echo address and value/count; read responses carry the byte count."""
    fc = request.function_code
    if fc in (3, 4):
        return len(response.registers) == request.count
    if fc == 1:
        return len(response.bits) >= request.count
    if fc == 5:
        return response.address == request.address and list(response.bits[:1]) == list(
            request.bits[:1]
        )
    if fc == 6:
        return response.address == request.address and list(response.registers) == list(
            request.registers
        )
    if fc == 16:
        return response.address == request.address and response.count == request.count
    return True
