"""Campaign time model: how long the planned acquisition and its calibration take, in physical s.

The platform moves every device of a station at once (`devices.platform.Platform.move_to`
commands them all, then waits until all are settled), so a station costs the slowest device's
rest-to-rest trapezoid (speed and acceleration limits, `devices/sim/motion_profile.travel_time`
is the same law; the AGV's straight line and its heading turn at once) plus that device's
settle time, then the trigger (exposure and the trigger box's readout). Physical platform time
only, what the simulators' physical clock counts (`devices.sim.devices.SimClock`): the host's
own latency (the driver polling for "in position", commanding the axes one by one) is not
platform time and not counted. Image transfer overlaps the drive to the next
station (the acquisition reads the frames while the platform moves on), so it only costs time
when it is longer than that drive. The route starts at the AGV's and the axes' home position.

The calibration campaign: each plate view costs ``plate_view_s`` (an operator re-presents the
plate: the paper's hardware has no plate robot) plus one exposure.

Every number comes from `CampaignKinematics`, which the task layer fills from
``configs/devices/platform.toml`` (commanded speeds) and ``simulator.toml`` (accelerations,
settle times, trigger readout): the same numbers the simulators run on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from pydantic import Field

from ivmp_core.params import Params

BREAKDOWN = ("driving", "lifting", "rotating", "settling", "exposing", "calibrating")


class CampaignKinematics(Params):
    """Platform kinematics (mm, deg, s). Defaults: the repository's device configs."""

    agv_speed_mm_s: float = Field(default=500.0, gt=0.0)
    agv_accel_mm_s2: float = Field(default=300.0, gt=0.0)
    agv_settle_s: float = Field(default=1.0, ge=0.0)
    agv_turn_speed_deg_s: float = Field(default=10.0, gt=0.0)
    agv_turn_accel_deg_s2: float = Field(default=20.0, gt=0.0)
    lift_speed_mm_s: float = Field(default=100.0, gt=0.0)
    lift_accel_mm_s2: float = Field(default=200.0, gt=0.0)
    lift_settle_s: float = Field(default=0.3, ge=0.0)
    axis_speed_deg_s: float = Field(default=30.0, gt=0.0)
    axis_accel_deg_s2: float = Field(default=60.0, gt=0.0)
    axis_settle_s: float = Field(default=0.2, ge=0.0)
    exposure_s: float = Field(default=0.01, ge=0.0)
    readout_s: float = Field(default=0.05, ge=0.0)
    transfer_s: float = Field(default=0.0, ge=0.0)
    home_agv_xy_mm: tuple[float, float] = (0.0, 0.0)
    home_lift_mm: float = 450.0
    plate_view_s: float = Field(default=20.0, ge=0.0)


@dataclass(frozen=True)
class CampaignTime:
    """``total_s`` (physical seconds) and its parts (`BREAKDOWN` keys, seconds, summing to the
    total); ``station_s`` (n,) seconds per station in route order (move + settle + shot)."""

    total_s: float
    breakdown: dict[str, float]
    station_s: np.ndarray


def travel_time_s(distance: float, v_max: float, a_max: float) -> float:
    """Rest-to-rest time over ``distance`` under a speed and an acceleration limit."""
    d = abs(float(distance))
    if d == 0.0:
        return 0.0
    if d <= v_max * v_max / a_max:
        return 2.0 * math.sqrt(d / a_max)
    return d / v_max + v_max / a_max


def campaign_time(
    stations: pd.DataFrame, kin: CampaignKinematics, plate_views: int = 0
) -> CampaignTime:
    """Time of visiting ``stations`` (route order; the STATIONS columns ``agv_x_mm, agv_y_mm,
    lift_mm, yaw_deg, pitch_deg, roll_deg`` and, when present, ``agv_heading_deg``) from home,
    one shot each, plus the calibration's ``plate_views``."""
    parts = dict.fromkeys(BREAKDOWN, 0.0)
    here = np.array([*kin.home_agv_xy_mm, kin.home_lift_mm, 0.0, 0.0, 0.0, 0.0])
    if "agv_heading_deg" not in stations:
        stations = stations.assign(agv_heading_deg=0.0)
    per_station = []
    shot = kin.exposure_s + kin.readout_s
    prev_transfer = 0.0
    for row in stations.itertuples(index=False):
        there = np.array(
            [
                row.agv_x_mm,
                row.agv_y_mm,
                row.lift_mm,
                row.yaw_deg,
                row.pitch_deg,
                row.roll_deg,
                row.agv_heading_deg,
            ]
        )
        drive = max(
            travel_time_s(
                float(np.hypot(*(there[:2] - here[:2]))), kin.agv_speed_mm_s, kin.agv_accel_mm_s2
            ),
            travel_time_s(there[6] - here[6], kin.agv_turn_speed_deg_s, kin.agv_turn_accel_deg_s2),
        )
        lift = travel_time_s(there[2] - here[2], kin.lift_speed_mm_s, kin.lift_accel_mm_s2)
        rot = max(
            travel_time_s(there[k] - here[k], kin.axis_speed_deg_s, kin.axis_accel_deg_s2)
            for k in (3, 4, 5)
        )
        ends = {
            "driving": drive + (kin.agv_settle_s if drive > 0 else 0.0),
            "lifting": lift + (kin.lift_settle_s if lift > 0 else 0.0),
            "rotating": rot + (kin.axis_settle_s if rot > 0 else 0.0),
        }
        # The slowest device sets the pace; its travel is booked under its name, the settle
        # time (of that device) under settling; the others move meanwhile, at no cost.
        slowest = max(ends, key=lambda k: ends[k])
        travel = {"driving": drive, "lifting": lift, "rotating": rot}[slowest]
        move = max(ends[slowest], prev_transfer)
        parts[slowest] += travel
        parts["settling"] += move - travel
        parts["exposing"] += shot
        per_station.append(move + shot)
        prev_transfer = kin.transfer_s
        here = there
    parts["exposing"] += prev_transfer  # the last station's frames
    parts["calibrating"] = plate_views * (kin.plate_view_s + shot)
    total = float(sum(parts.values()))
    return CampaignTime(total, parts, np.asarray(per_station, dtype=float))
