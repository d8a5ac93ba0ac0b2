"""Shared pieces of the simulated controllers, and the simulated camera trigger box.

Device models (`TriggerSim` here, `devices.sim.motion.MotionSim`) are state machines over their
vendor register map, driven by a shared `SimClock`; the RTU responder (`devices.sim.rtu_server`)
calls them for each request and turns a `ModbusReject` into a Modbus exception response, so the
wire protocol and the physics stay separate.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from devices.registers import Register, TriggerMap, encode_value
from devices.sim.config import TriggerSimParams

ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_FAILURE, DEVICE_BUSY = 1, 2, 3, 4, 6


class ModbusReject(Exception):
    """Raised by a device model to answer with a Modbus exception response."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class SimClock:
    """Simulated seconds since start, running `time_scale` times faster than the wall clock.

    ``physical`` (the default of `SimulatorConfig.clock`): the clock counts the platform's
    physical time only, not the wall time our own drivers, the host and a rendering camera
    spend, which a scaled clock counts `time_scale` times over as if the platform had spent it.
    Each device states with `hold` the simulated instant until which it is busy (its motion and
    settling, a readout). Once every device is at rest the clock stops; commands then take
    effect at that instant, as if the host had sent them all at once, and the clock starts again
    when a busy device is looked at (`release`: the host polling a moving axis, or reading the
    trigger box it just fired), so the driver's one-by-one commanding of five axes costs no
    platform time. A device whose future is scheduled in time (e-stops, obstacles) holds the
    clock running (`math.inf`).
    """

    def __init__(self, time_scale: float = 1.0, physical: bool = False) -> None:
        self.time_scale = time_scale
        self.physical = physical
        self._t = 0.0
        self._wall = time.monotonic()
        self._holds: dict[str, float] = {}
        self._running = not physical
        self._lock = threading.Lock()

    def _advance(self) -> float:
        wall = time.monotonic()
        t = self._t
        if self._running:
            t += (wall - self._wall) * self.time_scale
            if self.physical:
                horizon = max(self._holds.values(), default=-math.inf)
                if t >= horizon:
                    t, self._running = max(self._t, horizon), False
        self._t, self._wall = t, wall
        return t

    def now(self) -> float:
        with self._lock:
            return self._advance()

    def hold(self, name: str, until_s: float) -> None:
        """Device ``name`` is physically busy until simulated ``until_s`` (inf: indefinitely)."""
        with self._lock:
            self._advance()  # the time up to here passes under the previous holds
            self._holds[name] = until_s

    def release(self, name: str) -> None:
        """Device ``name`` is being looked at: run on if it is busy (a no-op when scaled)."""
        with self._lock:
            self._advance()
            if self._holds.get(name, -math.inf) > self._t:
                self._running = True


def words_of(reg: Register) -> range:
    return range(reg.address, reg.address + reg.words)


class TriggerSim:
    """The trigger box: writing its fire coil ON fires both cameras once.

    It is busy for `readout_s` after a fire (cameras exposing and reading out) and answers a fire
    request in that window with exception 06, so a duplicated request never fires twice. The
    counter and the latched timestamp (sim microseconds) of the last fire are input registers.
    `on_fire(counter, t_s)` lets the simulator set record the true pose at the instant of firing.
    """

    def __init__(
        self,
        name: str,
        rmap: TriggerMap,
        params: TriggerSimParams,
        clock: SimClock,
        on_fire: Callable[[int, float], None] | None = None,
    ) -> None:
        self.name, self.map, self.params, self.clock = name, rmap, params, clock
        self.on_fire = on_fire
        self.counter = 0
        self._last_fire_s = 0.0
        self._busy_until = -1.0
        self._guard_until_wall = -1.0
        self._fault = False
        self._busy_injections = 0
        self._lock = threading.RLock()

    def read(self, table: str, address: int, count: int) -> list[int]:
        with self._lock:
            if table != "input":
                raise ModbusReject(ILLEGAL_ADDRESS)
            self.clock.release(self.name)
            now, m, bits = self.clock.now(), self.map, self.map.status_bits
            busy = self._busy(now)
            status = (0 if busy or self._fault else 1 << bits.ready) | (
                1 << bits.busy if busy else 0
            )
            status |= 1 << bits.fault if self._fault else 0
            words = {m.status.address: status}
            for reg, value in (
                (m.counter, self.counter),
                (m.timestamp_us, round(self._last_fire_s * 1e6)),
            ):
                words.update(
                    zip(words_of(reg), encode_value(reg, value, m.word_order), strict=True)
                )
            try:
                return [words[a] for a in range(address, address + count)]
            except KeyError:
                raise ModbusReject(ILLEGAL_ADDRESS) from None

    def write(self, address: int, values: list[int]) -> None:
        raise ModbusReject(ILLEGAL_ADDRESS)

    def read_coils(self, address: int, count: int) -> list[bool]:
        with self._lock:
            if address != self.map.fire_coil or count != 1:
                raise ModbusReject(ILLEGAL_ADDRESS)
            return [self._busy(self.clock.now())]

    def write_coil(self, address: int, value: bool) -> None:
        with self._lock:
            if address != self.map.fire_coil:
                raise ModbusReject(ILLEGAL_ADDRESS)
            if not value:
                return
            now = self.clock.now()
            if self._busy_injections:
                self._busy_injections -= 1
                raise ModbusReject(DEVICE_BUSY)
            if self._fault:
                raise ModbusReject(DEVICE_FAILURE)
            if self._busy(now):
                raise ModbusReject(DEVICE_BUSY)
            self.counter += 1
            self._last_fire_s = now
            self._busy_until = now + self.params.readout_s
            self.clock.hold(self.name, self._busy_until)
            # Also at least 20 ms of wall time, so a duplicated request frame finds the box
            # still busy even when the simulated clock runs fast (not physical time: not held).
            self._guard_until_wall = time.monotonic() + 0.02
            if self.on_fire is not None:
                self.on_fire(self.counter, now)

    def _busy(self, now: float) -> bool:
        return now < self._busy_until or time.monotonic() < self._guard_until_wall

    def inject_busy(self, count: int = 1) -> None:
        with self._lock:
            self._busy_injections += count

    def inject_fault(self, code: int = 1) -> None:
        with self._lock:
            self._fault = code != 0
