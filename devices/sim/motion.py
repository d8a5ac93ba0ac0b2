"""Simulated motion controller (AGV, lifting slide, rotary axis) with physics.

`MotionSim` answers its vendor register map: targets, speeds and a command register in,
status word and position readback out. Travel follows speed- and acceleration-limited
profiles (`devices.sim.motion_profile`), then a damped settling oscillation; obstacles stop the AGV
(it resumes when they clear, by itself or on a new start command), e-stops halt and latch.

Truth: each completed move ends at `target + error`, the error drawn within the configured
accuracy from a generator seeded by (seed, device, target) -- not by the move history -- so a
resumed acquisition reaches exactly the poses of an uninterrupted one. At rest the readback is
`truth + encoder offset` (fixed per move, ~N(0, noise)); while moving it is the instantaneous
position plus fresh noise. `true_position()` is the physical pose (no encoder offset).

One controller's register map, motion profile, physics and fault injection drive one state machine
(the simulated time advances all of them together), so they stay in one module of ~400 lines.
"""

from __future__ import annotations

import math
import threading
import zlib
from dataclasses import dataclass

import numpy as np

from devices.registers import (
    COORDINATES,
    SPEED_GROUPS,
    MotionMap,
    Register,
    decode_value,
    encode_value,
)
from devices.sim.config import MotionSimParams, Obstacle
from devices.sim.devices import (
    DEVICE_BUSY,
    DEVICE_FAILURE,
    ILLEGAL_ADDRESS,
    ILLEGAL_FUNCTION,
    ILLEGAL_VALUE,
    ModbusReject,
    SimClock,
    words_of,
)
from devices.sim.motion_profile import Profile, plan_move, plan_stop, settle_offset
from ivmp_core.errors import InputError

ESTOP_DECEL_FACTOR = 5.0  # a quick stop ramps down five times harder than a normal stop


@dataclass
class _Group:
    """One independently profiled group of coordinates (the AGV's xy line, its heading, ...)."""

    coords: tuple[str, ...]
    origin: np.ndarray
    direction: np.ndarray
    profile: Profile
    complete: bool = True  # the profile ends at the commanded target (not an interrupted move)
    v_max: float = 1.0
    a_max: float = 1.0
    goal: np.ndarray | None = None  # where a complete move ends, exactly (not origin + s * dir)

    def position(self, t: float) -> np.ndarray:
        if self.complete and self.goal is not None and t >= self.profile.t_end:
            return self.goal
        s, _ = self.profile.at(t)
        return self.origin + self.direction * s

    def speed(self, t: float) -> float:
        return self.profile.at(t)[1]


@dataclass
class _ObstacleState:
    spec: Obstacle
    start: float | None = None  # sim time it appeared
    cleared: bool = False

    def active(self, t: float) -> bool:
        return (
            self.start is not None
            and not self.cleared
            and self.start <= t < self.start + self.spec.clear_after_s
        )


class MotionSim:
    """A motion controller: registers in, physics out. Thread-safe."""

    def __init__(
        self,
        name: str,
        rmap: MotionMap,
        params: MotionSimParams,
        clock: SimClock,
        seed: int = 0,
    ) -> None:
        self.name, self.map, self.params, self.clock, self.seed = name, rmap, params, clock, seed
        self.coords = COORDINATES[rmap.kind]
        for key in ("accuracy", "noise", "settle_amplitude", "home"):
            if set(getattr(params, key)) != set(self.coords):
                raise InputError(f"simulator {name}.{key} must name exactly {list(self.coords)}")
        if set(params.accel) != set(SPEED_GROUPS[rmap.kind]):
            raise InputError(f"simulator {name}.accel must name {list(SPEED_GROUPS[rmap.kind])}")
        self._lock = threading.RLock()
        self._rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
        self._holding: dict[int, int] = {}
        home = params.home
        for coord in self.coords:
            self._store(rmap.targets[coord], home[coord])
        for reg in rmap.speeds.values():
            self._store(reg, reg.max if reg.max is not None else 1.0)
        self._holding[rmap.command.address] = 0
        self._groups = {
            g: _Group(
                coords,
                np.array([home[c] for c in coords]),
                np.zeros(len(coords)),
                Profile(-params.settle_s, 0.0),  # at rest, settled, from the start
            )
            for g, coords in SPEED_GROUPS[rmap.kind].items()
        }
        self._encoder = {c: 0.0 for c in self.coords}
        self._commanded = dict(home)
        self._estop = False
        self._fault_code = 0
        self._idle_incomplete = False  # stopped short of the target (stop, e-stop, obstacle)
        self._resume_pending = False
        self._busy_injections = 0
        self._obstacles = [_ObstacleState(o) for o in params.obstacles]
        self._estops = sorted(params.estop_at_s)
        self._t_last = 0.0
        self._publish()

    # -- register access (called by the RTU responder) -----------------------------------
    def read(self, table: str, address: int, count: int) -> list[int]:
        with self._lock:
            if table == "input":  # the host looks at the axis: a moving one makes time run
                self.clock.release(self.name)
            # One instant for the events and the reply: reading the clock twice let a reply
            # show an obstacle as cleared before its clearing (and the auto-resume) was applied.
            now = self.clock.now()
            self._advance(now)
            self._publish()
            if table == "holding":
                try:
                    return [self._holding[a] for a in range(address, address + count)]
                except KeyError:
                    raise ModbusReject(ILLEGAL_ADDRESS) from None
            words = self._input_words(now)
            try:
                return [words[a] for a in range(address, address + count)]
            except KeyError:
                raise ModbusReject(ILLEGAL_ADDRESS) from None

    def write(self, address: int, values: list[int]) -> None:
        with self._lock:
            now = self.clock.now()
            self._advance(now)
            if self._busy_injections:
                self._busy_injections -= 1
                raise ModbusReject(DEVICE_BUSY)
            addrs = range(address, address + len(values))
            if any(a not in self._holding for a in addrs):
                raise ModbusReject(ILLEGAL_ADDRESS)
            trial = dict(self._holding)
            trial.update(zip(addrs, values, strict=True))
            for reg in [*self.map.targets.values(), *self.map.speeds.values()]:
                if any(a in addrs for a in words_of(reg)):
                    value = decode_value(
                        reg, [trial[a] for a in words_of(reg)], self.map.word_order
                    )
                    if (
                        reg.min is not None
                        and value < reg.min
                        or reg.max is not None
                        and value > reg.max
                    ):
                        raise ModbusReject(ILLEGAL_VALUE)
            previous, self._holding = self._holding, trial
            if self.map.command.address in addrs:
                try:
                    self._command(trial[self.map.command.address], now)
                except ModbusReject:
                    self._holding = previous
                    raise
                finally:
                    self._publish()

    def read_coils(self, address: int, count: int) -> list[bool]:
        raise ModbusReject(ILLEGAL_FUNCTION)

    def write_coil(self, address: int, value: bool) -> None:
        raise ModbusReject(ILLEGAL_FUNCTION)

    # -- test and CLI hooks ----------------------------------------------------------------
    def inject_busy(self, count: int = 1) -> None:
        """Answer the next `count` write requests with exception 06 (device busy)."""
        with self._lock:
            self._busy_injections += count

    def inject_fault(self, code: int) -> None:
        """Latch a drive fault (status fault bit, fault-code register); cleared by reset."""
        with self._lock:
            now = self.clock.now()
            self._advance(now)
            self._halt(now, ESTOP_DECEL_FACTOR)
            self._fault_code = code
            self._publish()

    def press_estop(self) -> None:
        """The hardware e-stop button on this device."""
        with self._lock:
            now = self.clock.now()
            self._advance(now)
            self._halt(now, ESTOP_DECEL_FACTOR)
            self._estop = True
            self._publish()

    def add_obstacle(self, obstacle: Obstacle) -> None:
        with self._lock:
            self._obstacles.append(_ObstacleState(obstacle))
            self._publish()

    def true_position(self) -> dict[str, float]:
        """The physical pose now (sim truth, without encoder offset or noise)."""
        with self._lock:
            self.clock.release(self.name)
            now = self.clock.now()
            self._advance(now)
            return self._true_at(now)

    # -- physics ---------------------------------------------------------------------------
    def _store(self, reg: Register, value: float) -> None:
        for a, w in zip(words_of(reg), encode_value(reg, value, self.map.word_order), strict=True):
            self._holding[a] = w

    def _target(self) -> dict[str, float]:
        return {
            c: decode_value(r, [self._holding[a] for a in words_of(r)], self.map.word_order)
            for c, r in self.map.targets.items()
        }

    def _true_at(self, t: float) -> dict[str, float]:
        out: dict[str, float] = {}
        for g in self._groups.values():
            pos = g.position(t)
            if g.complete and not g.profile.moving(t):
                amp = np.array([self.params.settle_amplitude[c] for c in g.coords])
                pos = pos + np.sign(g.direction) * amp * settle_offset(
                    t - g.profile.t_end, 1.0, self.params.settle_s
                )
            out.update(zip(g.coords, (float(v) for v in pos), strict=True))
        return out

    def _publish(self) -> None:
        """Tell the clock until when this device is physically busy (`SimClock.hold`): the end
        of its motion and settling; indefinitely while e-stops or obstacles are scheduled or a
        resume is pending (their instants are simulated times the clock must reach)."""
        if self._estops or self._resume_pending or any(not o.cleared for o in self._obstacles):
            until = math.inf
        else:
            until = max(
                g.profile.t_end + (self.params.settle_s if g.complete else 0.0)
                for g in self._groups.values()
            )
        self.clock.hold(self.name, until)

    def _moving(self, t: float) -> bool:
        return any(g.profile.moving(t) for g in self._groups.values())

    def _settled(self, t: float) -> bool:
        return all(
            g.complete and t >= g.profile.t_end + self.params.settle_s
            for g in self._groups.values()
        )

    def _error_for(self, target: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
        key = [int(round(target[c] * 1000)) & 0xFFFFFFFF for c in self.coords]
        rng = np.random.default_rng([self.seed, zlib.crc32(self.name.encode()), *key])
        err, enc = {}, {}
        for c in self.coords:
            acc, noise = self.params.accuracy[c], self.params.noise[c]
            bound = max(acc - 4.0 * noise, 0.0)
            err[c] = float(np.clip(rng.normal(0.0, acc / 3.0), -bound, bound))
            enc[c] = float(np.clip(rng.normal(0.0, noise), -3 * noise, 3 * noise))
        return err, enc

    def _command(self, code: int, now: float) -> None:
        cmd = self.map.commands
        if code == cmd.start:
            if self._estop or self._fault_code:
                raise ModbusReject(DEVICE_FAILURE)
            if self._moving(now):
                if self._target() == self._commanded:
                    return  # a repeated start (a retry whose answer was lost): keep going
                raise ModbusReject(DEVICE_BUSY)
            if self._obstacle_active(now):
                self._resume_pending = True
                return
            self._start(now)
        elif code == cmd.stop:
            self._resume_pending = False
            self._halt(now, 1.0)
        elif code == cmd.estop:
            self._halt(now, ESTOP_DECEL_FACTOR)
            self._estop = True
        elif code == cmd.reset:
            self._estop = False
            self._fault_code = 0
        else:
            raise ModbusReject(ILLEGAL_VALUE)

    def _start(self, now: float) -> None:
        target = self._target()
        self._commanded = target
        err, self._encoder = self._error_for(target)
        here = self._true_at(now)
        self._idle_incomplete = False
        for gname, g in self._groups.items():
            goal = np.array([target[c] + err[c] for c in g.coords])
            start = np.array([here[c] for c in g.coords])
            delta = goal - start
            dist = float(np.linalg.norm(delta))
            if dist < 1e-9:
                if not g.complete:  # arrived by a resumed move of zero length
                    g.origin, g.direction, g.goal = start, np.zeros_like(start), goal
                    g.profile, g.complete = Profile(now, 0.0), True
                continue
            speed_reg = self.map.speeds[gname]
            v_max = decode_value(
                speed_reg, [self._holding[a] for a in words_of(speed_reg)], self.map.word_order
            )
            a_max = self.params.accel[gname]
            g.origin, g.direction, g.goal = start, delta / dist, goal
            g.profile = plan_move(now, 0.0, dist, v_max, a_max)
            g.complete, g.v_max, g.a_max = True, v_max, a_max

    def _halt(self, t: float, decel_factor: float) -> None:
        for g in self._groups.values():
            if not g.profile.moving(t):
                if g.complete and t < g.profile.t_end + self.params.settle_s:
                    g.complete = False
                continue
            s, v = g.profile.at(t)
            g.profile = plan_stop(t, s, v, g.a_max * decel_factor)
            g.complete = False
            self._idle_incomplete = True

    def _advance(self, now: float) -> None:
        """Apply the events (e-stops, obstacles appearing or clearing) that happened by `now`."""
        while True:
            events: list[tuple[float, str, int]] = []
            events += [(t, "estop", 0) for t in self._estops if t <= now]
            for i, o in enumerate(self._obstacles):
                if o.start is None:
                    t_hit = self._obstacle_time(o.spec, self._t_last, now)
                    if t_hit is not None:
                        events.append((t_hit, "appear", i))
                elif not o.cleared and o.start + o.spec.clear_after_s <= now:
                    events.append((o.start + o.spec.clear_after_s, "clear", i))
            if not events:
                self._t_last = max(self._t_last, now)
                return
            t, kind, i = min(events)
            t = max(t, self._t_last)
            if kind == "estop":
                self._estops.remove(min(self._estops))
                self._halt(t, ESTOP_DECEL_FACTOR)
                self._estop = True
            elif kind == "appear":
                self._obstacles[i].start = t
                if self._moving(t):
                    self._resume_pending = self.params.auto_resume
                    self._halt(t, 1.0)
            else:
                self._obstacles[i].cleared = True
                if self._resume_pending and not self._estop and not self._obstacle_active(t):
                    self._resume_pending = False
                    self._start(max([t, *(g.profile.t_end for g in self._groups.values())]))
            self._t_last = t

    def _obstacle_active(self, t: float) -> bool:
        return any(o.active(t) for o in self._obstacles)

    def _obstacle_time(self, spec: Obstacle, t_a: float, t_b: float) -> float | None:
        if spec.at_s is not None:
            return max(spec.at_s, t_a) if spec.at_s <= t_b else None
        if "x_mm" not in self.coords or not self._moving(t_a) and not self._moving(t_b):
            return None
        x_a, x_b = self._true_at(t_a)["x_mm"], self._true_at(t_b)["x_mm"]
        assert spec.at_x_mm is not None
        if (x_a - spec.at_x_mm) * (x_b - spec.at_x_mm) > 0 or x_a == x_b:
            return None
        lo, hi = t_a, t_b
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if (self._true_at(mid)["x_mm"] - spec.at_x_mm) * (x_a - spec.at_x_mm) > 0:
                lo = mid
            else:
                hi = mid
        return hi

    def _input_words(self, now: float) -> dict[int, int]:
        m, bits = self.map, self.map.status_bits
        moving = self._moving(now)
        obstacle = self._obstacle_active(now)
        status = 0
        if not moving and self._settled(now) and not self._estop and not self._fault_code:
            status |= 1 << bits.in_position
        if moving:
            status |= 1 << bits.moving
        if self._estop:
            status |= 1 << bits.estop
        if obstacle and bits.obstacle is not None:
            status |= 1 << bits.obstacle
        if self._fault_code:
            status |= 1 << bits.fault
        words = {m.status.address: status, m.fault_code.address: self._fault_code}
        true = self._true_at(now)
        for c, reg in m.actuals.items():
            if self._settled(now) and not moving:
                value = true[c] + self._encoder[c]
            else:
                value = true[c] + float(self._rng.normal(0.0, self.params.noise[c]))
            words.update(zip(words_of(reg), encode_value(reg, value, m.word_order), strict=True))
        return words
