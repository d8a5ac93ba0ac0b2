"""The device simulators of a platform, running on pseudo-terminals: `run_simulators(config)`.

    with run_simulators(load_devices_config("configs/devices"), seed=7) as sims:
        platform = Platform(cfg.platform, ports=sims)   # sims maps bus name -> port path
        ...
        sims.truth_at(record.counter)                   # true pose when the cameras fired

One relay + responder per bus (see `devices.sim.relay`, `devices.sim.rtu_server`); devices sharing a
bus share its responder, which stays silent for units it does not host. Production code reaches
them through `devices.platform_backends.open_platform`; the command line is `devices.sim.cli`.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

import pandas as pd

from devices.config import DevicesConfig
from devices.platform import STATION_FIELDS
from devices.registers import MotionMap, TriggerMap
from devices.sim.config import Obstacle
from devices.sim.devices import SimClock, TriggerSim
from devices.sim.motion import MotionSim
from devices.sim.relay import Fault, PtyRelay
from devices.sim.rtu_server import RtuResponder, SimDevice

DEFAULT_CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "devices"


class SimulatorSet(Mapping[str, str]):
    """Running simulators. As a mapping: bus name -> the port path a driver opens.

    Also the truth (`true_pose()`, `truth_at(counter)`, `truth_frame()`) and the test hooks:
    `inject(bus, kind, ...)` for wire faults, `unplug(bus, s)`, `press_estop(device)`,
    `add_obstacle(...)`, `device(name)` for device-level faults (busy, drive fault).
    """

    def __init__(self, config: DevicesConfig, directory: Path) -> None:
        self.config = config
        self.directory = directory
        sim = config.simulator
        platform = config.platform
        self.clock = SimClock(sim.time_scale, physical=sim.clock == "physical")
        self._truth: list[dict[str, Any]] = []
        self._truth_lock = threading.Lock()
        self.truth_stream: TextIO | None = None
        self.devices: dict[str, MotionSim | TriggerSim] = {}
        for name, spec in platform.devices.items():
            rmap = platform.register_maps[spec.register_map]
            if isinstance(rmap, TriggerMap):
                self.devices[name] = TriggerSim(name, rmap, sim.trigger, self.clock, self._on_fire)
            else:
                assert isinstance(rmap, MotionMap)
                self.devices[name] = MotionSim(name, rmap, sim.devices[name], self.clock, sim.seed)
        self.relays: dict[str, PtyRelay] = {}
        self.responders: dict[str, RtuResponder] = {}
        try:
            for bus_name, bus in platform.buses.items():
                units: dict[int, SimDevice] = {
                    spec.unit: self.devices[n]
                    for n, spec in platform.devices.items()
                    if spec.bus == bus_name
                }
                if not units:
                    continue
                relay = PtyRelay(bus_name, directory / bus_name, bus, sim.relay, seed=sim.seed)
                self.relays[bus_name] = relay
                self.responders[bus_name] = RtuResponder(
                    bus_name,
                    relay.device_port,
                    units,
                    bus.baudrate,
                    bus.bits_per_char,
                    sim.response_latency_s,
                ).start()
                relay.start()
        except BaseException:
            self.close()
            raise

    # -- Mapping[str, str] -------------------------------------------------------------------
    def __getitem__(self, bus: str) -> str:
        return self.relays[bus].port

    def __iter__(self) -> Iterator[str]:
        return iter(self.relays)

    def __len__(self) -> int:
        return len(self.relays)

    @property
    def ports(self) -> dict[str, str]:
        return dict(self)

    # -- truth -------------------------------------------------------------------------------
    def true_pose(self) -> dict[str, float]:
        """The physical pose now, as station fields (mm, deg)."""
        poses = {n: d.true_position() for n, d in self.devices.items() if isinstance(d, MotionSim)}
        return {f: poses[d][c] for f, (d, c) in STATION_FIELDS.items()}

    def _on_fire(self, counter: int, t_s: float) -> None:
        row: dict[str, Any] = {
            "trigger_counter": counter,
            "sim_time_s": t_s,
            "t_ns": time.time_ns(),
        }
        row.update(self.true_pose())
        with self._truth_lock:
            self._truth.append(row)
            if self.truth_stream is not None:
                self.truth_stream.write(json.dumps(row) + "\n")
                self.truth_stream.flush()

    def truth_at(self, counter: int) -> dict[str, float]:
        """True pose (station fields) at the instant fire number `counter` happened."""
        with self._truth_lock:
            for row in self._truth:
                if row["trigger_counter"] == counter:
                    return {f: row[f] for f in STATION_FIELDS}
        raise KeyError(f"no fire with counter {counter}")

    def truth_frame(self) -> pd.DataFrame:
        """One row per fire: trigger_counter int64, sim_time_s float64, t_ns int64, and the
        seven station fields (float64, mm / deg) of the true pose."""
        cols = ["trigger_counter", "sim_time_s", "t_ns", *STATION_FIELDS]
        with self._truth_lock:
            return pd.DataFrame(list(self._truth), columns=cols).astype(
                {"trigger_counter": "int64", "t_ns": "int64"}
            )

    # -- faults and events -------------------------------------------------------------------
    def inject(
        self, bus: str, kind: str, direction: str = "response", count: int = 1, **kw: float
    ) -> None:
        self.relays[bus].inject(Fault(kind, direction, **kw), count)  # type: ignore[arg-type]

    def unplug(self, bus: str, duration_s: float) -> None:
        self.relays[bus].unplug(duration_s)

    def device(self, name: str) -> MotionSim | TriggerSim:
        return self.devices[name]

    def press_estop(self, device: str) -> None:
        sim = self.devices[device]
        assert isinstance(sim, MotionSim)
        sim.press_estop()

    def add_obstacle(self, obstacle: Obstacle, device: str = "agv") -> None:
        sim = self.devices[device]
        assert isinstance(sim, MotionSim)
        sim.add_obstacle(obstacle)

    def close(self) -> None:
        for relay in self.relays.values():
            relay.stop()
        for responder in self.responders.values():
            responder.stop()


def quick_config(base: DevicesConfig | None = None, time_scale: float = 50.0) -> DevicesConfig:
    """`base` with simulated time running `time_scale` x faster and the drivers' timeouts and
    polling tightened to match: for tests and quick demos (ptys answer in a few ms)."""
    base = base if base is not None else DevicesConfig()
    fast_bus = {
        "timeout_s": 0.05,
        "retries": 3,
        "busy_backoff_s": 0.005,
        "busy_max_wait_s": 0.5,
        "reconnect_attempts": 25,
        "reconnect_delay_s": 0.02,
    }
    platform = base.platform
    buses = {n: b.model_copy(update=fast_bus) for n, b in platform.buses.items()}
    motion = platform.motion.model_copy(
        update={
            "poll_interval_s": 0.002,
            "move_timeout_s": 20.0,
            "obstacle_timeout_s": 3.0,
            "stop_timeout_s": 3.0,
            "trigger_timeout_s": 1.0,
        }
    )
    return base.model_copy(
        update={
            "platform": platform.model_copy(update={"buses": buses, "motion": motion}),
            "simulator": base.simulator.scaled(time_scale),
        }
    )


@contextmanager
def run_simulators(
    config: DevicesConfig | None = None,
    *,
    seed: int | None = None,
    time_scale: float | None = None,
    directory: Path | str | None = None,
) -> Iterator[SimulatorSet]:
    """Start all simulators; yields the set (a mapping bus -> port path); stops them on exit."""
    config = config if config is not None else DevicesConfig()
    update: dict[str, Any] = {}
    if seed is not None:
        update["seed"] = seed
    if time_scale is not None:
        update["time_scale"] = config.simulator.scaled(time_scale).time_scale
    if update:
        config = config.model_copy(update={"simulator": config.simulator.model_copy(update=update)})
    own_dir = directory is None
    path = Path(tempfile.mkdtemp(prefix="ivmp-sim-")) if directory is None else Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    sims = SimulatorSet(config, path)
    try:
        yield sims
    finally:
        sims.close()
        if own_dir:
            shutil.rmtree(path, ignore_errors=True)
