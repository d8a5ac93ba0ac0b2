"""Parameters of the device simulators: physics, positioning error, obstacles, faults.

Figures chosen for the simulated platform (documented here because the paper gives only the
rotating platform's):

- rotary axes: positioning accuracy 0.5 deg (paper §2: "not more than 0.5 deg"), speed
  0.05-30 deg/s (paper), acceleration 60 deg/s^2, encoder noise 0.01 deg, settle 0.2 s;
- lifting slide (0.45-2.5 m, paper): ball-screw class, accuracy 1 mm, 100 mm/s, 200 mm/s^2,
  noise 0.05 mm, settle 0.3 s;
- AGV: laser-navigated class, stop accuracy 10 mm in x and y and 0.5 deg in heading, 500 mm/s,
  300 mm/s^2, 10 deg/s turning, noise 0.5 mm / 0.02 deg, settle 1.0 s (chassis sway dies out).

Per-device dicts are keyed by coordinate (`x_mm`, `height_mm`, `angle_deg`) or by speed group
(`linear_mm_s`, `speed_deg_s`, for accelerations in that unit per second). A TOML file overrides
any subset: the before-validators merge it over the defaults below.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import Field, model_validator

from ivmp_core.params import Params


class Obstacle(Params):
    """Something steps into the AGV's protective field.

    It appears at sim time `at_s`, or when the AGV passes `at_x_mm` while moving (whichever is
    given), and clears `clear_after_s` later (inf: it never clears).
    """

    at_s: float | None = Field(default=None, ge=0.0)
    at_x_mm: float | None = None
    clear_after_s: float = Field(default=2.0, gt=0.0)

    @model_validator(mode="after")
    def _one_trigger(self) -> Obstacle:
        if (self.at_s is None) == (self.at_x_mm is None):
            raise ValueError("give exactly one of at_s or at_x_mm")
        return self


class MotionSimParams(Params):
    """Physics of one simulated motion controller (units in the dict keys)."""

    accel: dict[str, float]
    accuracy: dict[str, float]
    noise: dict[str, float]
    settle_s: float = Field(ge=0.0)
    settle_amplitude: dict[str, float]
    home: dict[str, float]
    obstacles: list[Obstacle] = []
    estop_at_s: list[float] = []
    auto_resume: bool = False


class TriggerSimParams(Params):
    """The simulated trigger box: busy while the cameras expose and read out."""

    readout_s: float = Field(default=0.05, ge=0.0)


class FaultRates(Params):
    """Per-frame probabilities of random faults on one relay direction (0 = never)."""

    drop: float = Field(default=0.0, ge=0.0, le=1.0)
    corrupt: float = Field(default=0.0, ge=0.0, le=1.0)
    delay: float = Field(default=0.0, ge=0.0, le=1.0)
    duplicate: float = Field(default=0.0, ge=0.0, le=1.0)
    wrong_unit: float = Field(default=0.0, ge=0.0, le=1.0)
    delay_s: float = Field(default=0.2, ge=0.0)


class RelayParams(Params):
    """The wire between driver and simulator."""

    emulate_wire_time: bool = True
    requests: FaultRates = FaultRates()
    responses: FaultRates = FaultRates()


_AXIS: dict[str, Any] = {
    "accel": {"speed_deg_s": 60.0},
    "accuracy": {"angle_deg": 0.5},
    "noise": {"angle_deg": 0.01},
    "settle_s": 0.2,
    "settle_amplitude": {"angle_deg": 0.05},
    "home": {"angle_deg": 0.0},
}
DEFAULT_SIM_DEVICES: dict[str, dict[str, Any]] = {
    "agv": {
        "accel": {"linear_mm_s": 300.0, "angular_deg_s": 20.0},
        "accuracy": {"x_mm": 10.0, "y_mm": 10.0, "heading_deg": 0.5},
        "noise": {"x_mm": 0.5, "y_mm": 0.5, "heading_deg": 0.02},
        "settle_s": 1.0,
        "settle_amplitude": {"x_mm": 2.0, "y_mm": 2.0, "heading_deg": 0.05},
        "home": {"x_mm": 0.0, "y_mm": 0.0, "heading_deg": 0.0},
    },
    "lift": {
        "accel": {"speed_mm_s": 200.0},
        "accuracy": {"height_mm": 1.0},
        "noise": {"height_mm": 0.05},
        "settle_s": 0.3,
        "settle_amplitude": {"height_mm": 0.3},
        "home": {"height_mm": 450.0},
    },
    "pan": dict(_AXIS),
    "tilt": dict(_AXIS),
    "roll": dict(_AXIS),
}


def merge_defaults(defaults: Mapping[str, Any], data: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge `data` over `defaults` (tables merge, values and arrays replace)."""
    out: dict[str, Any] = dict(defaults)
    for key, value in data.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_defaults(out[key], value)
        else:
            out[key] = value
    return out


class SimulatorConfig(Params):
    """Everything the simulators need beyond the register maps and bus settings."""

    seed: int = 0
    time_scale: float = Field(default=1.0, gt=0.0, le=1000.0)
    # "physical": the clock stops while every device is at rest (`SimClock`), so trigger
    # timestamps count the platform's motion, settling and readout, not the host's wall time
    # times time_scale; "scaled": wall time times time_scale throughout.
    clock: Literal["physical", "scaled"] = "physical"
    response_latency_s: float = Field(default=0.001, ge=0.0)
    devices: dict[str, MotionSimParams] = Field(
        default_factory=lambda: {k: MotionSimParams(**v) for k, v in DEFAULT_SIM_DEVICES.items()}
    )
    trigger: TriggerSimParams = TriggerSimParams()
    relay: RelayParams = RelayParams()

    @model_validator(mode="before")
    @classmethod
    def _merge(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and isinstance(data.get("devices"), Mapping):
            data = dict(data)
            data["devices"] = merge_defaults(DEFAULT_SIM_DEVICES, data["devices"])
        return data

    def scaled(self, time_scale: float) -> SimulatorConfig:
        """The same simulators with their clocks running `time_scale` times faster than wall time."""
        if not math.isfinite(time_scale) or time_scale <= 0:
            raise ValueError("time_scale must be a positive number")
        return self.model_copy(update={"time_scale": time_scale})
