"""Which platform a device configuration names, and opening it: on the serial ports it names, or
on the device simulators started for it (`devices.sim.simulator_set`).

The platform's counterpart of `devices.camera_backends.make_camera`: production code (the acquire
stage) opens real and simulated devices through these two factories and never reaches into
`devices.sim` itself. The simulators' module is imported only when they are asked for.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from devices.config import DevicesConfig
from devices.modbus import DeviceLog
from devices.platform import Platform

if TYPE_CHECKING:
    from devices.sim.simulator_set import SimulatorSet


@contextmanager
def open_platform(
    config: DevicesConfig, *, simulate: bool, seed: int | None = None, log: DeviceLog | None = None
) -> Iterator[tuple[Platform, SimulatorSet | None]]:
    """The platform of `config` and, when `simulate`, the running simulators it talks to (their
    truth: the achieved pose at every trigger); None for real ports. Closed (the simulators
    stopped after the platform) on exit. `seed`: the simulators' (None: the config's)."""
    if not simulate:
        with Platform(config.platform, log=log) as platform:
            yield platform, None
        return
    from devices.sim.simulator_set import run_simulators

    with (
        run_simulators(config, seed=seed) as sims,
        Platform(config.platform, ports=sims, log=log) as platform,
    ):
        yield platform, sims
