"""The simulators' physical clock: platform time only, never the host's wall time scaled up."""

from __future__ import annotations

import math
import time

import pandas as pd

from devices.platform import Platform, Station
from devices.sim.devices import SimClock
from devices.sim.simulator_set import quick_config, run_simulators
from ivmp_core.planning.campaign_time import campaign_time
from tasks.stages.plan import kinematics_from

A = Station(800.0, -2600.0, 0.0, 1500.0, 45.0, 5.0, 0.0)
B = Station(1600.0, -2600.0, 0.0, 900.0, 135.0, -5.0, 90.0)


def test_physical_clock_stops_at_the_last_hold() -> None:
    clock = SimClock(50.0, physical=True)
    time.sleep(0.02)
    assert clock.now() == 0.0  # nothing busy yet: no time passes
    clock.hold("agv", 0.5)
    time.sleep(0.02)
    assert clock.now() == 0.0  # commanded, but nobody waits for it yet (the host commands on)
    clock.release("lift")  # an idle device looked at: still nothing runs
    assert clock.now() == 0.0
    clock.release("agv")
    time.sleep(0.05)  # 2.5 s at 50x, but the device was busy for 0.5 s only
    assert clock.now() == 0.5
    clock.hold("lift", 0.7)
    clock.hold("agv", math.inf)  # a scheduled event: the clock runs as scaled
    clock.release("agv")
    time.sleep(0.02)
    assert clock.now() > 0.7
    scaled = SimClock(50.0)
    time.sleep(0.02)
    assert scaled.now() >= 0.9  # 0.02 s wall at 50x (the scaled clock never stops)


def test_trigger_times_count_the_move_not_the_host() -> None:
    """Two fires a move apart, the host idle for 0.5 s wall between them (25 s at 50x, what a
    rendering camera costs): the device clock advances by the physical move alone, as the
    campaign model predicts it (within 10 %)."""
    cfg = quick_config(time_scale=50.0)
    with run_simulators(cfg, seed=3) as sims, Platform(cfg.platform, ports=sims) as platform:
        platform.move_to(A)
        a = platform.trigger()
        time.sleep(0.5)
        platform.move_to(B)
        time.sleep(0.5)
        b = platform.trigger()
    measured_s = (b.device_time_us - a.device_time_us) / 1e6
    rows = pd.DataFrame(
        [
            {
                "agv_x_mm": s.agv_x_mm,
                "agv_y_mm": s.agv_y_mm,
                "lift_mm": s.lift_height_mm,
                "yaw_deg": s.pan_deg,
                "pitch_deg": s.tilt_deg,
                "roll_deg": s.roll_deg,
            }
            for s in (A, B)
        ]
    )
    predicted_s = float(campaign_time(rows, kinematics_from(cfg)).station_s[1])
    assert abs(measured_s / predicted_s - 1.0) < 0.10, (measured_s, predicted_s)
