"""The platform facade: AGV + lifting slide + 3-axis rotating platform + trigger box.

    platform = Platform(config.platform, ports=sims)          # or real ports from the config
    readback = platform.move_to(station)                      # idempotent; returns the readback
    record = platform.trigger()                                # refuses unless all in position
    rows = DeviceLog.to_frame(platform.log.drain())            # every exchange, for Parquet

A station is seven floats (`Station`); the planner produces them. Moves run concurrently on all
devices; the facade polls until every device reports in position within its tolerance, pausing
while the AGV reports an obstacle and re-issuing start once it clears (or aborting after
`motion.obstacle_timeout_s`). A latched e-stop on any device stops everything and raises.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from devices.config import PlatformConfig
from devices.errors import (
    DeviceError,
    DeviceFaultError,
    EStopError,
    MotionTimeoutError,
    NotInPositionError,
    ObstacleTimeoutError,
)
from devices.modbus import DeviceLog, RtuClient
from devices.motion import MotionDriver, MotionStatus
from devices.registers import MotionMap, TriggerMap
from devices.trigger import TriggerBox
from ivmp_core.errors import InputError

# Station field -> (device, coordinate).
STATION_FIELDS: dict[str, tuple[str, str]] = {
    "agv_x_mm": ("agv", "x_mm"),
    "agv_y_mm": ("agv", "y_mm"),
    "agv_heading_deg": ("agv", "heading_deg"),
    "lift_height_mm": ("lift", "height_mm"),
    "pan_deg": ("pan", "angle_deg"),
    "tilt_deg": ("tilt", "angle_deg"),
    "roll_deg": ("roll", "angle_deg"),
}
MOTION_DEVICES = ("agv", "lift", "pan", "tilt", "roll")
# Column names of `ivmp_core.planning.path_plan.plan_stations` (yaw = pan, pitch = tilt), also accepted.
STATION_ALIASES = {"lift_mm": "lift_height_mm", "yaw_deg": "pan_deg", "pitch_deg": "tilt_deg"}


@dataclass(frozen=True)
class Station:
    """Commanded pose: AGV on the floor (mm, deg), lift height (mm), platform axes (deg)."""

    agv_x_mm: float
    agv_y_mm: float
    agv_heading_deg: float
    lift_height_mm: float
    pan_deg: float
    tilt_deg: float
    roll_deg: float

    @classmethod
    def from_mapping(cls, row: Mapping[str, Any]) -> Station:
        """From a dict or table row holding the seven fields (extra keys ignored).

        The planner's names `lift_mm`, `yaw_deg`, `pitch_deg` stand for `lift_height_mm`,
        `pan_deg`, `tilt_deg`.
        """
        row = {STATION_ALIASES.get(str(k), str(k)): v for k, v in dict(row).items()}
        missing = [f for f in STATION_FIELDS if f not in row]
        if missing:
            raise InputError(f"station is missing {missing}")
        values = {f: float(row[f]) for f in STATION_FIELDS}
        bad = [f for f, v in values.items() if not math.isfinite(v)]
        if bad:
            raise InputError(f"station field {bad[0]} is not a finite number")
        return cls(**values)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class Readback:
    """Device readbacks (same fields as `Station`) and the host time they were read (ns)."""

    agv_x_mm: float
    agv_y_mm: float
    agv_heading_deg: float
    lift_height_mm: float
    pan_deg: float
    tilt_deg: float
    roll_deg: float
    t_ns: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


@dataclass(frozen=True)
class TriggerRecord:
    """A confirmed fire of both cameras with the readback checked just before it."""

    counter: int
    device_time_us: int
    host_time_ns: int
    readback: Readback

    def as_dict(self) -> dict[str, float | int]:
        return {
            "trigger_counter": self.counter,
            "trigger_device_time_us": self.device_time_us,
            "trigger_t_ns": self.host_time_ns,
            **{f"readback_{k}": v for k, v in self.readback.as_dict().items()},
        }


class Platform:
    """Composes the drivers from a `PlatformConfig`; `ports` overrides bus ports by bus name."""

    def __init__(
        self,
        config: PlatformConfig,
        ports: Mapping[str, str] | None = None,
        log: DeviceLog | None = None,
    ) -> None:
        self.config = config.with_ports(dict(ports)) if ports is not None else config
        self.log = log if log is not None else DeviceLog()
        self.buses: dict[str, RtuClient] = {}
        try:
            used = {spec.bus for spec in self.config.devices.values()}
            for bus in sorted(used):
                self.buses[bus] = RtuClient(bus, self.config.buses[bus], self.log)
            self.motion: dict[str, MotionDriver] = {}
            for name in MOTION_DEVICES:
                spec = self.config.devices[name]
                rmap = self.config.register_maps[spec.register_map]
                assert isinstance(rmap, MotionMap)
                self.motion[name] = MotionDriver(name, self.buses[spec.bus], spec, rmap)
            spec = self.config.devices["trigger"]
            tmap = self.config.register_maps[spec.register_map]
            assert isinstance(tmap, TriggerMap)
            self.trigger_box = TriggerBox("trigger", self.buses[spec.bus], spec, tmap)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> Platform:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- motion ----------------------------------------------------------------------------
    def targets_for(self, station: Station | Mapping[str, Any]) -> dict[str, dict[str, float]]:
        """Per-device targets of a station, validated against each device's travel range."""
        st = station if isinstance(station, Station) else Station.from_mapping(station)
        targets: dict[str, dict[str, float]] = {name: {} for name in MOTION_DEVICES}
        for f in fields(Station):
            device, coord = STATION_FIELDS[f.name]
            targets[device][coord] = getattr(st, f.name)
        for name, target in targets.items():
            self.motion[name].check_target(target)
        return targets

    def move_to(self, station: Station | Mapping[str, Any]) -> Readback:
        """Drive every device to `station` and wait until all are in position; the readback.

        Idempotent: devices already settled at their target are not commanded again.
        """
        targets = self.targets_for(station)
        stop_s = self.config.motion.stop_timeout_s
        for name, target in targets.items():
            try:
                self.motion[name].command_move(target, stop_timeout_s=stop_s)
            except (EStopError, DeviceFaultError) as exc:
                self._halt_for(exc)
        return self.wait_in_position()

    def wait_in_position(self) -> Readback:
        """Poll until every device is settled within tolerance of its target; the readback."""
        m = self.config.motion
        agv = self.motion["agv"]
        start = time.monotonic()
        paused_since: float | None = None
        paused_total = 0.0
        while True:
            statuses = self._poll_all()
            now = time.monotonic()
            agv_status = statuses["agv"]
            if agv_status.obstacle:
                if paused_since is None:
                    paused_since = now
                elif now - paused_since > m.obstacle_timeout_s:
                    self._stop_all()
                    p = agv_status.positions
                    raise ObstacleTimeoutError(
                        "agv",
                        agv.unit,
                        f"obstacle did not clear within {m.obstacle_timeout_s:g} s; move aborted at "
                        f"x={p['x_mm']:.1f} mm y={p['y_mm']:.1f} mm",
                    )
            elif paused_since is not None:
                paused_total += now - paused_since
                paused_since = None
                if not agv_status.moving and not agv_status.in_position:
                    agv.resume()
                    continue
            if all(self.motion[n].settled(s) for n, s in statuses.items()):
                return self._readback(statuses)
            moving_time = now - start - paused_total - (now - paused_since if paused_since else 0.0)
            if moving_time > m.move_timeout_s:
                self._stop_all()
                late = [n for n, s in statuses.items() if not self.motion[n].settled(s)]
                first = self.motion[late[0]]
                raise MotionTimeoutError(
                    late[0],
                    first.unit,
                    f"not in position after {m.move_timeout_s:g} s (also late: {late[1:] or 'none'})",
                )
            time.sleep(m.poll_interval_s)

    def readback(self) -> Readback:
        """Current readback of every device (no checks)."""
        return self._readback({n: d.status() for n, d in self.motion.items()})

    # -- trigger ---------------------------------------------------------------------------
    def trigger(self) -> TriggerRecord:
        """Fire both cameras once, only if every device is settled within tolerance."""
        statuses = self._poll_all()
        for name, status in statuses.items():
            driver = self.motion[name]
            if driver.settled(status):
                continue
            off = driver.off_target(status)
            if off:
                c, d = next(iter(off.items()))
                why = f"{c} is {d:+.3f} off target (tolerance {driver.tolerances[c]:g})"
            else:
                why = "moving" if status.moving else "in-position bit not set"
            raise NotInPositionError(name, driver.unit, f"refusing to trigger: {why}")
        fire = self.trigger_box.fire(self.config.motion.trigger_timeout_s)
        return TriggerRecord(
            fire.counter, fire.device_time_us, fire.host_time_ns, self._readback(statuses)
        )

    def trigger_count(self) -> int:
        """Fires the trigger box has counted (to tell, after a crash, whether a fire happened)."""
        return self.trigger_box.count()

    # -- safety ----------------------------------------------------------------------------
    def estop(self) -> list[str]:
        """Emergency-stop every motion device; returns the devices that could not be reached."""
        unreachable = []
        for name, driver in self.motion.items():
            try:
                driver.estop()
            except DeviceError:
                unreachable.append(name)
        return unreachable

    def reset(self) -> None:
        """Clear latched e-stops and faults on every motion device."""
        for driver in self.motion.values():
            driver.reset()

    def stop(self) -> None:
        self._stop_all()

    def close(self) -> None:
        for bus in self.buses.values():
            bus.close()

    # -- internals -------------------------------------------------------------------------
    def _poll_all(self) -> dict[str, MotionStatus]:
        statuses = {n: d.status() for n, d in self.motion.items()}
        for name, status in statuses.items():
            try:
                self.motion[name].raise_for(status)
            except (EStopError, DeviceFaultError) as exc:
                self._halt_for(exc)
        return statuses

    def _halt_for(self, exc: EStopError | DeviceFaultError) -> None:
        """One device e-stopped or faulted: stop (e-stop) every device, then raise."""
        if isinstance(exc, EStopError):
            self.estop()
            raise EStopError(
                exc.device,
                exc.unit,
                "emergency stop latched; all devices stopped; reset() to continue",
            ) from None
        self._stop_all()
        raise exc

    def _stop_all(self) -> None:
        for driver in self.motion.values():
            try:
                driver.stop()
            except DeviceError:
                pass

    @staticmethod
    def _readback(statuses: Mapping[str, MotionStatus]) -> Readback:
        values = {f: statuses[d].positions[c] for f, (d, c) in STATION_FIELDS.items()}
        return Readback(**values, t_ns=max(s.t_ns for s in statuses.values()))
