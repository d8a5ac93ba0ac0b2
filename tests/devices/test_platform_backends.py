"""`open_platform`: the simulated platform reached through the same factory as the real one."""

from __future__ import annotations

from pathlib import Path

import pytest

from devices.errors import DeviceError
from devices.modbus import DeviceLog
from devices.platform import Station
from devices.platform_backends import open_platform
from devices.sim.simulator_set import quick_config

CFG = quick_config(time_scale=50.0)
A = Station(800.0, -2600.0, 1.0, 1500.0, 45.0, 5.0, 0.0)


def test_the_simulated_platform_reaches_a_station_and_records_the_truth() -> None:
    log = DeviceLog()
    with open_platform(CFG, simulate=True, seed=21, log=log) as (platform, sims):
        assert sims is not None and set(sims) == set(CFG.platform.buses)
        assert platform.log is log
        platform.move_to(A)
        record = platform.trigger()
        truth = sims.truth_at(record.counter)
        assert abs(truth["agv_x_mm"] - A.agv_x_mm) <= 10.0
        assert abs(truth["pan_deg"] - A.pan_deg) <= 0.5
        ports = [Path(p) for p in sims.values()]
        assert all(p.exists() for p in ports)
    assert not any(p.exists() for p in ports)  # the simulators stopped with the platform


def test_real_ports_that_do_not_exist_are_refused() -> None:
    """Not simulated: the config's own ports are opened (here absent), no simulator starts."""
    with pytest.raises((DeviceError, OSError)):  # noqa: PT012
        with open_platform(CFG, simulate=False) as (platform, sims):
            assert sims is None
            platform.move_to(A)
