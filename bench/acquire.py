"""Acquisition bench: Modbus RTU round trip over the pty relay, and simulated acquisition time.

    .venv/bin/python bench/acquire.py [--n 1000] [--time-scale 20] [--seed 0]

1. Driver round trip (FC04 read of one axis's status block, 4 registers) over the relay that
   emulates wire time at 115200 baud (and 9600 for comparison): median and p99 against the wire
   time of the bytes alone (the floor no driver can beat).
2. Motion + settle + trigger per station, through the real drivers and simulators, for the
   default plan (`ivmp_core.planning.path_plan.plan_stations` on the default scene and rig; 24 stations),
   against the paper's 0.13 h per inspection (Table 5). The simulators run `--time-scale` times
   faster than real time; the real-time estimate per station is the simulated physics (travel
   from speed/acceleration limits + settling, predicted from the profiles) plus the measured
   driver overhead (Modbus polling, commands, trigger), which does not scale.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from devices.config import DevicesConfig  # noqa: E402
from devices.modbus import DeviceLog, RtuClient  # noqa: E402
from devices.platform import Platform, Station  # noqa: E402
from devices.sim.motion_profile import travel_time  # noqa: E402
from devices.sim.simulator_set import quick_config, run_simulators  # noqa: E402

PAPER_INSPECTION_S = 0.13 * 3600.0  # Table 5: IVMP, 50-150 feature points


def round_trips(baud: int, n: int, seed: int) -> tuple[list[float], float]:
    """Durations (ms) of n FC04 reads over the relay at `baud`, and the wire-time floor (ms)."""
    cfg = quick_config(DevicesConfig(), time_scale=1.0)
    buses = {
        k: b.model_copy(update={"baudrate": baud, "timeout_s": 0.5})
        for k, b in cfg.platform.buses.items()
    }
    cfg = cfg.model_copy(update={"platform": cfg.platform.model_copy(update={"buses": buses})})
    log = DeviceLog()
    with run_simulators(cfg, seed=seed) as sims:
        client = RtuClient(
            "platform",
            cfg.platform.buses["platform"].model_copy(update={"port": sims["platform"]}),
            log,
        )
        try:
            for _ in range(n):
                client.read_registers("pan", 2, 0x0020, 4, "input")
        finally:
            client.close()
    ms = [r.duration_ns / 1e6 for r in log.records() if r.outcome == "ok"]
    assert len(ms) == n, "faults on a clean line"
    bits = cfg.platform.buses["platform"].bits_per_char
    floor = (8 + 5 + 2 * 4) * bits / baud * 1e3
    return ms, floor


def default_stations() -> tuple[list[Station], str]:
    try:
        from ivmp_core.geometry.camera_model import default_rig
        from ivmp_core.planning.path_plan import PlanParams, plan_stations
        from ivmp_core.simulation.scene import SceneParams, build_scene
    except ImportError as exc:  # the planner is being written elsewhere
        source = f"built-in list (planner unavailable: {exc})"
    else:
        plan = plan_stations(build_scene(SceneParams()), default_rig("quick"), PlanParams())
        rows = plan.stations.to_dict("records")
        return [
            Station.from_mapping(r) for r in rows
        ], f"ivmp_core.planning.path_plan default plan ({len(rows)} stations)"
    stations = []
    for k in range(6):  # six AGV stops along a 10 m panel, four attitudes each
        for pan, roll in ((45.0, 0.0), (45.0, 90.0), (135.0, 90.0), (135.0, 0.0)):
            stations.append(Station(-350.0 + 2140.0 * k, -2500.0, 0.0, 1550.0, pan, 0.0, roll))
    return stations, source


def physics_s(cfg: DevicesConfig, here: Station, there: Station) -> float:
    """Predicted time for all devices (moving concurrently) to arrive and settle."""
    plat, sim = cfg.platform, cfg.simulator
    times = []
    agv = sim.devices["agv"]
    speeds = plat.devices["agv"].speeds
    dist = float(np.hypot(there.agv_x_mm - here.agv_x_mm, there.agv_y_mm - here.agv_y_mm))
    turn = abs(there.agv_heading_deg - here.agv_heading_deg)
    agv_t = max(
        travel_time(dist, speeds["linear_mm_s"], agv.accel["linear_mm_s"]),
        travel_time(turn, speeds["angular_deg_s"], agv.accel["angular_deg_s"]),
    )
    times.append(agv_t + (agv.settle_s if dist or turn else 0.0))
    lift = sim.devices["lift"]
    d = abs(there.lift_height_mm - here.lift_height_mm)
    speed = plat.devices["lift"].speeds["speed_mm_s"]
    times.append(travel_time(d, speed, lift.accel["speed_mm_s"]) + (lift.settle_s if d else 0.0))
    for name, field in (("pan", "pan_deg"), ("tilt", "tilt_deg"), ("roll", "roll_deg")):
        axis = sim.devices[name]
        d = abs(getattr(there, field) - getattr(here, field))
        speed = plat.devices[name].speeds["speed_deg_s"]
        times.append(
            travel_time(d, speed, axis.accel["speed_deg_s"]) + (axis.settle_s if d else 0.0)
        )
    return max(times)


def acquisition(stations: list[Station], time_scale: float, seed: int) -> dict[str, list[float]]:
    cfg = quick_config(DevicesConfig(), time_scale=time_scale)
    home = Station(0.0, 0.0, 0.0, 450.0, 0.0, 0.0, 0.0)
    out: dict[str, list[float]] = {"wall": [], "sim": [], "physics": [], "exchanges": []}
    with run_simulators(cfg, seed=seed) as sims, Platform(cfg.platform, ports=sims) as platform:
        platform.move_to(stations[0])  # drive from the parking position to the start
        here = stations[0]
        platform.log.drain()
        for i, station in enumerate(stations):
            t_sim, t_wall = sims.clock.now(), time.perf_counter()
            platform.move_to(station)
            platform.trigger()
            out["wall"].append(time.perf_counter() - t_wall)
            out["sim"].append(sims.clock.now() - t_sim)
            out["physics"].append(physics_s(cfg, here if i else station, station))
            out["exchanges"].append(float(len(platform.log.drain())))
            here = station
    del home
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--time-scale", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rt115, floor115 = round_trips(115200, args.n, args.seed)
    rt96, floor96 = round_trips(9600, max(args.n // 10, 20), args.seed)
    stations, source = default_stations()
    acq = acquisition(stations, args.time_scale, args.seed)

    s = args.time_scale
    overhead = [w - p / s for w, p in zip(acq["wall"], acq["physics"], strict=True)]
    realtime = [p + o for p, o in zip(acq["physics"], overhead, strict=True)]
    n = len(stations)
    per_station_paper = PAPER_INSPECTION_S / n
    total = sum(realtime)

    def p99(x: list[float]) -> float:
        return float(np.percentile(x, 99))

    rows = [
        (
            "RTU round trip @115200, median (ms)",
            statistics.median(rt115),
            floor115,
            "wire-time floor",
        ),
        ("RTU round trip @115200, p99 (ms)", p99(rt115), floor115, "wire-time floor"),
        ("RTU round trip @9600, median (ms)", statistics.median(rt96), floor96, "wire-time floor"),
        (
            "Modbus exchanges per station (mean)",
            statistics.mean(acq["exchanges"]),
            float("nan"),
            "",
        ),
        ("driver overhead per station (s, real)", statistics.mean(overhead), float("nan"), ""),
        (
            "physics per station (s, travel+settle)",
            statistics.mean(acq["physics"]),
            per_station_paper,
            "paper 0.13 h / stations",
        ),
        (
            "per station, real-time estimate (s)",
            statistics.mean(realtime),
            per_station_paper,
            "paper 0.13 h / stations",
        ),
        (
            "per station, simulated clock (s)",
            statistics.mean(acq["sim"]),
            per_station_paper,
            f"(incl. polling x{s:g})",
        ),
        (f"default plan, {n} stations, real-time est. (h)", total / 3600, 0.13, "paper Table 5"),
        (f"default plan wall time at time scale {s:g} (s)", sum(acq["wall"]), float("nan"), ""),
    ]
    print(f"stations: {source}; seed {args.seed}; {args.n} round trips at 115200 baud")
    print(f"{'measure':48s} {'ours':>10s} {'baseline':>10s} {'ratio':>7s}  baseline is")
    for name, ours, base, what in rows:
        ratio = ours / base if base == base and base else float("nan")
        base_txt = f"{base:10.3f}" if base == base else f"{'-':>10s}"
        ratio_txt = f"{ratio:7.2f}" if ratio == ratio else f"{'-':>7s}"
        print(f"{name:48s} {ours:10.3f} {base_txt} {ratio_txt}  {what}")


if __name__ == "__main__":
    main()
