"""Device configuration: serial buses, which device sits where, motion limits, register maps.

Files in `configs/devices/`:

- `platform.toml`  -> `PlatformConfig` (buses, devices, motion timing);
- `simulator.toml` -> `SimulatorConfig` (see `devices.sim.config`);
- every other `*.toml` is a register map (`devices.registers`), named by its file stem and
  referenced from `platform.toml` as `devices.<name>.register_map = "<stem>"`.

`parse_devices_config({stem: parsed_toml, ...})` validates a set of parsed files (the flow's
config loader reads them); `load_devices_config(directory)` reads and validates a directory.
Defaults live in code (the reference controllers the simulators emulate); files override any
subset: tables merge over the defaults, values replace.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from devices.registers import COORDINATES, MotionMap, TriggerMap, parse_register_map
from devices.sim.config import SimulatorConfig, merge_defaults
from ivmp_core.errors import InputError
from ivmp_core.params import Params, describe_validation_error

# Device names the platform facade composes, and the register-map kind each must use.
ROLES: dict[str, str] = {
    "agv": "agv",
    "lift": "lift",
    "pan": "rotary_axis",
    "tilt": "rotary_axis",
    "roll": "rotary_axis",
    "trigger": "trigger_box",
}


class BusParams(Params):
    """One serial line (RS-485 segment) and how the master treats it."""

    port: str = ""
    baudrate: int = Field(default=115200, ge=300, le=4_000_000)
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    timeout_s: float = Field(default=0.1, gt=0.0, le=10.0)
    retries: int = Field(default=3, ge=0, le=10)
    busy_backoff_s: float = Field(default=0.02, gt=0.0)
    busy_max_wait_s: float = Field(default=2.0, ge=0.0)
    reconnect_attempts: int = Field(default=10, ge=0, le=1000)
    reconnect_delay_s: float = Field(default=0.2, ge=0.0)

    @property
    def bits_per_char(self) -> int:
        return 1 + self.bytesize + (0 if self.parity == "N" else 1) + self.stopbits


class DeviceSpec(Params):
    """Where one device is wired and how it is driven."""

    bus: str
    unit: int = Field(ge=1, le=247)
    register_map: str
    speeds: dict[str, float] = {}
    tolerances: dict[str, float] = {}


class MotionParams(Params):
    """Polling and time bounds of the platform facade (wall-clock seconds)."""

    poll_interval_s: float = Field(default=0.05, ge=0.0)
    move_timeout_s: float = Field(default=300.0, gt=0.0)
    obstacle_timeout_s: float = Field(default=60.0, gt=0.0)
    stop_timeout_s: float = Field(default=10.0, gt=0.0)
    trigger_timeout_s: float = Field(default=2.0, gt=0.0)


DEFAULT_PLATFORM: dict[str, Any] = {
    "buses": {"agv": {}, "platform": {}, "trigger": {}},
    "devices": {
        "agv": {
            "bus": "agv",
            "unit": 1,
            "register_map": "agv_reference",
            "speeds": {"linear_mm_s": 500.0, "angular_deg_s": 10.0},
            "tolerances": {"x_mm": 12.0, "y_mm": 12.0, "heading_deg": 0.6},
        },
        "lift": {
            "bus": "platform",
            "unit": 1,
            "register_map": "lift_reference",
            "speeds": {"speed_mm_s": 100.0},
            "tolerances": {"height_mm": 1.5},
        },
        **{
            name: {
                "bus": "platform",
                "unit": unit,
                "register_map": "rotary_axis_reference",
                "speeds": {"speed_deg_s": 30.0},
                "tolerances": {"angle_deg": 0.5},
            }
            for name, unit in (("pan", 2), ("tilt", 3), ("roll", 4))
        },
        "trigger": {"bus": "trigger", "unit": 1, "register_map": "trigger_box_reference"},
    },
}


def _reg(address: int, **kw: Any) -> dict[str, Any]:
    return {"address": address, **kw}


def _angle(address: int, lo: float, hi: float, table: str = "holding") -> dict[str, Any]:
    return _reg(address, words=2, signed=True, scale=0.001, min=lo, max=hi, table=table)


DEFAULT_MAPS: dict[str, dict[str, Any]] = {
    "agv_reference": {
        "kind": "agv",
        "vendor": "IVMP reference",
        "model": "AGV-R1 (simulated)",
        "targets": {
            "x_mm": _reg(0x0100, words=2, signed=True, scale=0.1, min=-100000, max=100000),
            "y_mm": _reg(0x0102, words=2, signed=True, scale=0.1, min=-100000, max=100000),
            "heading_deg": _angle(0x0104, -180.0, 180.0),
        },
        "speeds": {
            "linear_mm_s": _reg(0x0110, scale=1.0, min=1.0, max=1000.0),
            "angular_deg_s": _reg(0x0111, scale=0.1, min=0.1, max=30.0),
        },
        "command": _reg(0x0120),
        "status": _reg(0x0200, table="input"),
        "actuals": {
            "x_mm": _reg(0x0201, words=2, signed=True, scale=0.1, table="input"),
            "y_mm": _reg(0x0203, words=2, signed=True, scale=0.1, table="input"),
            "heading_deg": _angle(0x0205, -360.0, 360.0, table="input"),
        },
        "fault_code": _reg(0x0207, table="input"),
        "status_bits": {"in_position": 0, "moving": 1, "estop": 2, "obstacle": 3, "fault": 4},
    },
    "lift_reference": {
        "kind": "lift",
        "vendor": "IVMP reference",
        "model": "LS-2500 (simulated)",
        "targets": {"height_mm": _reg(0x0010, words=2, scale=0.01, min=450.0, max=2500.0)},
        "speeds": {"speed_mm_s": _reg(0x0014, scale=0.1, min=1.0, max=200.0)},
        "command": _reg(0x0018),
        "status": _reg(0x0020, table="input"),
        "actuals": {"height_mm": _reg(0x0021, words=2, signed=True, scale=0.01, table="input")},
        "fault_code": _reg(0x0023, table="input"),
    },
    "rotary_axis_reference": {
        "kind": "rotary_axis",
        "vendor": "IVMP reference",
        "model": "RT-3 axis (simulated)",
        "targets": {"angle_deg": _angle(0x0010, -180.0, 180.0)},
        "speeds": {"speed_deg_s": _reg(0x0012, scale=0.01, min=0.05, max=30.0)},
        "command": _reg(0x0013),
        "status": _reg(0x0020, table="input"),
        "actuals": {"angle_deg": _angle(0x0021, -360.0, 360.0, table="input")},
        "fault_code": _reg(0x0023, table="input"),
    },
    "trigger_box_reference": {
        "kind": "trigger_box",
        "vendor": "IVMP reference",
        "model": "TB-2 (simulated)",
        "fire_coil": 0x0000,
        "status": _reg(0x0000, table="input"),
        "counter": _reg(0x0001, words=2, table="input"),
        "timestamp_us": _reg(0x0003, words=4, table="input"),
    },
}


class PlatformConfig(Params):
    """Buses, devices and motion timing of the whole platform (what the drivers need)."""

    buses: dict[str, BusParams]
    devices: dict[str, DeviceSpec]
    motion: MotionParams = MotionParams()
    register_maps: dict[str, Annotated[MotionMap | TriggerMap, Field(discriminator="kind")]] = (
        Field(default_factory=dict)
    )

    @model_validator(mode="before")
    @classmethod
    def _merge(cls, data: Any) -> Any:
        data = dict(data) if isinstance(data, Mapping) else {}
        out = merge_defaults(DEFAULT_PLATFORM, data)
        out["register_maps"] = merge_defaults(DEFAULT_MAPS, data.get("register_maps", {}))
        return out

    @model_validator(mode="after")
    def _check(self) -> PlatformConfig:
        missing = sorted(set(ROLES) - set(self.devices))
        if missing:
            raise ValueError(f"devices {missing} are missing")
        seen: dict[tuple[str, int], str] = {}
        for name, spec in self.devices.items():
            if spec.bus not in self.buses:
                raise ValueError(f"devices.{name}.bus {spec.bus!r} is not a configured bus")
            if spec.register_map not in self.register_maps:
                raise ValueError(f"devices.{name}.register_map {spec.register_map!r} not found")
            rmap = self.register_maps[spec.register_map]
            if name in ROLES and rmap.kind != ROLES[name]:
                raise ValueError(f"devices.{name} needs a {ROLES[name]} map, got {rmap.kind}")
            if (spec.bus, spec.unit) in seen:
                raise ValueError(f"devices.{name} and {seen[spec.bus, spec.unit]} share a unit")
            seen[spec.bus, spec.unit] = name
            if isinstance(rmap, MotionMap):
                if set(spec.speeds) - set(rmap.speeds):
                    raise ValueError(
                        f"devices.{name}.speeds: unknown {set(spec.speeds) - set(rmap.speeds)}"
                    )
                if set(spec.tolerances) - set(COORDINATES[rmap.kind]):
                    raise ValueError(f"devices.{name}.tolerances: unknown keys")
        return self

    def with_ports(self, ports: Mapping[str, str]) -> PlatformConfig:
        """A copy with bus ports replaced (e.g. by the simulators' pty paths)."""
        unknown = set(ports) - set(self.buses)
        if unknown:
            raise InputError(f"ports given for unknown buses {sorted(unknown)}")
        buses = {
            name: bus.model_copy(update={"port": ports[name]}) if name in ports else bus
            for name, bus in self.buses.items()
        }
        return self.model_copy(update={"buses": buses})


class DevicesConfig(Params):
    """Platform (drivers) plus simulator settings, as read from `configs/devices/`."""

    platform: PlatformConfig = Field(default_factory=lambda: PlatformConfig.model_validate({}))
    simulator: SimulatorConfig = SimulatorConfig()


def parse_devices_config(files: Mapping[str, Mapping[str, Any]]) -> DevicesConfig:
    """Validate parsed TOML files keyed by file stem (`platform`, `simulator`, map names)."""
    platform = dict(files.get("platform", {}))
    maps = {k: v for k, v in files.items() if k not in ("platform", "simulator")}
    platform["register_maps"] = merge_defaults(maps, platform.get("register_maps", {}))
    return DevicesConfig.model_validate(
        {"platform": platform, "simulator": files.get("simulator", {})}
    )


def load_devices_config(directory: Path | str) -> DevicesConfig:
    """Read every `*.toml` in `directory` and validate them together."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: device config directory not found")
    files = {}
    for path in sorted(directory.glob("*.toml")):
        try:
            files[path.stem] = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: invalid TOML ({exc})") from None
    try:
        return parse_devices_config(files)
    except ValidationError as exc:
        raise InputError(f"{directory}: {describe_validation_error(exc)}") from None


def load_register_map(path: Path | str) -> MotionMap | TriggerMap:
    """Read and validate one register-map file."""
    path = Path(path)
    return parse_register_map(tomllib.loads(path.read_text()))
