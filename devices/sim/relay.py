"""The wire between a driver and its simulator: two pty pairs and a relay thread between them.

    driver --- pty A (driver opens `port`, a stable symlink) === relay === pty B --- simulator

Pseudo-terminals move bytes instantly whatever baud rate is set, so the relay holds each frame
for its wire time (bits per character / baud per byte) before passing it on, and serialises
frames per direction as a real line would. It recognises a frame by its RTU length (via the
pymodbus framer) or, for damaged data, by 3.5 characters of silence, and can inject faults into
whole frames: drop, corrupt (one bit flipped), delay, duplicate, wrong_unit (address byte
changed, CRC recomputed) and unplug (pty A closed, as when a USB adapter is pulled, and
recreated `duration_s` later behind the same symlink, as udev's /dev/serial/by-id links are).
"""

from __future__ import annotations

import errno
import heapq
import os
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU

from devices.config import BusParams
from devices.sim.config import FaultRates, RelayParams

Direction = Literal["request", "response"]
FAULT_KINDS = ("drop", "corrupt", "delay", "duplicate", "wrong_unit", "unplug")


@dataclass(frozen=True)
class Fault:
    """One fault applied to the next frame travelling in `direction`."""

    kind: str
    direction: Direction = "response"
    delay_s: float = 0.2
    duration_s: float = 0.5


def _open_pair() -> tuple[int, int]:
    master, slave = os.openpty()
    tty.setraw(slave)  # before any peer opens it, so no byte is ever cooked
    os.set_blocking(master, False)
    return master, slave


class PtyRelay:
    """Relay between a driver-side pty (behind symlink `link`) and a simulator-side pty."""

    def __init__(self, name: str, link: Path, bus: BusParams, params: RelayParams, seed: int = 0):
        self.name, self.link, self.params = name, Path(link), params
        self._char_s = bus.bits_per_char / bus.baudrate
        self._gap_s = max(3.5 * self._char_s, 0.00175)
        self._rng = np.random.default_rng([seed, 0x5E1A])
        self._framers = {
            "request": FramerRTU(DecodePDU(is_server=True)),
            "response": FramerRTU(DecodePDU(is_server=False)),
        }
        self._lock = threading.Lock()
        self._faults: dict[str, deque[Fault]] = {"request": deque(), "response": deque()}
        self._a_master: int | None = None
        self._a_slave: int | None = None
        self._plug()
        self._b_master, self._b_slave = _open_pair()
        self.device_port = os.ttyname(self._b_slave)
        self._replug_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"relay-{name}", daemon=True)
        self.frames: dict[str, int] = {"request": 0, "response": 0}
        self.faults_applied: list[tuple[float, str, str]] = []

    @property
    def port(self) -> str:
        """The path a driver opens."""
        return str(self.link)

    def start(self) -> PtyRelay:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._unplug_now()
        for fd in (self._b_master, self._b_slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def inject(self, fault: Fault | str, count: int = 1, **kw: float) -> None:
        """Queue `count` faults for the next frames (a `Fault` or its kind plus fields)."""
        f = fault if isinstance(fault, Fault) else Fault(fault, **kw)  # type: ignore[arg-type]
        if f.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {f.kind!r}; expected one of {FAULT_KINDS}")
        with self._lock:
            self._faults[f.direction].extend([f] * count)

    def clear_faults(self) -> None:
        """Forget faults queued but not yet applied."""
        with self._lock:
            for queue in self._faults.values():
                queue.clear()

    def unplug(self, duration_s: float) -> None:
        """Pull the driver-side adapter now and plug it back in after `duration_s`."""
        with self._lock:
            self._unplug_now()
            self._replug_at = time.monotonic() + duration_s

    # -- pty A lifecycle -------------------------------------------------------------------
    def _plug(self) -> None:
        self._a_master, self._a_slave = _open_pair()
        tmp = self.link.with_name(self.link.name + ".tmp")
        tmp.unlink(missing_ok=True)
        os.symlink(os.ttyname(self._a_slave), tmp)
        os.replace(tmp, self.link)

    def _unplug_now(self) -> None:
        self.link.unlink(missing_ok=True)
        for fd in (self._a_master, self._a_slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._a_master = self._a_slave = None

    # -- the relay loop --------------------------------------------------------------------
    def _run(self) -> None:
        rx = {"request": b"", "response": b""}
        first = {"request": 0.0, "response": 0.0}
        last = {"request": 0.0, "response": 0.0}
        line_free = {"request": 0.0, "response": 0.0}
        pending: list[tuple[float, int, str, bytes]] = []
        seq = 0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                if self._replug_at is not None and now >= self._replug_at:
                    self._replug_at = None
                    self._plug()
                a_master = self._a_master
            fds = [self._b_master] + ([a_master] if a_master is not None else [])
            timeout = 0.02
            if pending:
                timeout = min(timeout, max(pending[0][0] - now, 0.0))
            if any(rx.values()):
                timeout = min(timeout, self._gap_s)
            try:
                readable, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                continue
            now = time.monotonic()
            for fd in readable:
                direction = "request" if fd == a_master else "response"
                try:
                    chunk = os.read(fd, 4096)
                except BlockingIOError:
                    continue
                except OSError as exc:
                    # EIO: no process holds the slave open; EBADF: unplugged meanwhile.
                    if exc.errno == errno.EIO:
                        time.sleep(0.005)
                    continue
                if chunk:
                    if not rx[direction]:
                        first[direction] = now
                    rx[direction] += chunk
                    last[direction] = now
            for direction in ("request", "response"):
                buf = rx[direction]
                if not buf:
                    continue
                if not (
                    self._frame_complete(direction, buf) or now - last[direction] >= self._gap_s
                ):
                    continue
                rx[direction] = b""
                self.frames[direction] += 1
                wire = len(buf) * self._char_s if self.params.emulate_wire_time else 0.0
                at = max(first[direction], line_free[direction]) + wire
                for extra_s, data in self._apply_fault(direction, buf, wire):
                    seq += 1
                    heapq.heappush(pending, (at + extra_s, seq, direction, data))
                line_free[direction] = at
            while pending and pending[0][0] <= time.monotonic():
                _, _, direction, data = heapq.heappop(pending)
                fd_out = self._b_master if direction == "request" else self._a_master
                if fd_out is None:
                    continue  # unplugged: the answer is lost
                try:
                    os.write(fd_out, data)
                except OSError:
                    pass

    def _frame_complete(self, direction: str, buf: bytes) -> bool:
        framer = self._framers[direction]
        if len(buf) < framer.MIN_SIZE:
            return False
        # pymodbus 3.16.3 renamed the lookup to a private name; 3.16.0-3.16.2 have the public one.
        lookup = getattr(framer.decoder, "lookupPduClass", None) or framer.decoder._lookupPduClass
        cls: Any = lookup(buf)
        if cls is None:
            return False
        try:
            size = cls.calculateRtuFrameSize(buf)
        except Exception:  # noqa: BLE001 - pymodbus raises NotImplementedException for odd codes
            return False
        return bool(size) and len(buf) >= size

    def _apply_fault(
        self, direction: str, frame: bytes, wire_s: float
    ) -> list[tuple[float, bytes]]:
        with self._lock:
            fault = self._faults[direction].popleft() if self._faults[direction] else None
        if fault is None:
            fault = self._random_fault(direction)
        if fault is None:
            return [(0.0, frame)]
        self.faults_applied.append((time.monotonic(), direction, fault.kind))
        if fault.kind == "drop":
            return []
        if fault.kind == "corrupt":
            data = bytearray(frame)
            i = int(self._rng.integers(len(data)))
            data[i] ^= 1 << int(self._rng.integers(8))
            return [(0.0, bytes(data))]
        if fault.kind == "delay":
            return [(fault.delay_s, frame)]
        if fault.kind == "duplicate":
            return [(0.0, frame), (wire_s, frame)]
        if fault.kind == "wrong_unit":
            body = bytes([frame[0] % 247 + 1]) + frame[1:-2]
            return [(0.0, body + FramerRTU.compute_CRC(body).to_bytes(2, "big"))]
        # unplug: the frame is lost with the adapter
        self.unplug(fault.duration_s)
        return []

    def _random_fault(self, direction: str) -> Fault | None:
        rates: FaultRates = (
            self.params.requests if direction == "request" else self.params.responses
        )
        u = float(self._rng.random())
        for kind in ("drop", "corrupt", "delay", "duplicate", "wrong_unit"):
            p = getattr(rates, kind)
            if u < p:
                return Fault(kind, direction, delay_s=rates.delay_s)  # type: ignore[arg-type]
            u -= p
        return None
