"""The platform facade against all simulators: stations, truth, safety interlocks, obstacles."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from devices.config import DevicesConfig
from devices.errors import (
    DeviceFaultError,
    EStopError,
    MotionTimeoutError,
    NotInPositionError,
    ObstacleTimeoutError,
)
from devices.modbus import DeviceLog
from devices.platform import STATION_FIELDS, Platform, Station
from devices.sim.config import FaultRates, Obstacle
from devices.sim.devices import TriggerSim
from devices.sim.motion import MotionSim
from devices.sim.simulator_set import SimulatorSet, quick_config, run_simulators
from ivmp_core.errors import InputError

CFG = quick_config(time_scale=50.0)
A = Station(800.0, -2600.0, 1.0, 1500.0, 45.0, 5.0, 0.0)
B = Station(1600.0, -2600.0, 0.0, 900.0, 135.0, -5.0, 90.0)
NOISE = {
    "agv_x_mm": 0.5,
    "agv_y_mm": 0.5,
    "agv_heading_deg": 0.02,
    "lift_height_mm": 0.05,
    "pan_deg": 0.01,
    "tilt_deg": 0.01,
    "roll_deg": 0.01,
}
ACCURACY = {
    "agv_x_mm": 10.0,
    "agv_y_mm": 10.0,
    "agv_heading_deg": 0.5,
    "lift_height_mm": 1.0,
    "pan_deg": 0.5,
    "tilt_deg": 0.5,
    "roll_deg": 0.5,
}


def with_motion(cfg: DevicesConfig, **motion: float) -> DevicesConfig:
    p = cfg.platform
    return cfg.model_copy(
        update={"platform": p.model_copy(update={"motion": p.motion.model_copy(update=motion)})}
    )


@pytest.fixture
def rig() -> Iterator[tuple[SimulatorSet, Platform]]:
    with run_simulators(CFG, seed=21) as sims, Platform(CFG.platform, ports=sims) as platform:
        yield sims, platform


@pytest.fixture
def slow_rig() -> Iterator[tuple[SimulatorSet, Platform]]:
    """At 10x: a move to B takes ~1.5 s, so an event timed to land mid-move still does when
    a loaded machine delays the timer thread (at 50x the margin was ~0.1 s)."""
    cfg = quick_config(time_scale=10.0)
    with run_simulators(cfg, seed=21) as sims, Platform(cfg.platform, ports=sims) as platform:
        yield sims, platform


def starts_sent(log: DeviceLog, platform: Platform, device: str) -> int:
    driver = platform.motion[device]
    return sum(
        r.device == device
        and r.function_code == 6
        and r.address == driver.map.command.address
        and r.request_hex[8:12] == f"{driver.map.commands.start:04x}"
        and r.outcome == "ok"
        for r in log.records()
    )


def test_station_reached_triggered_and_true_pose_recorded(
    rig: tuple[SimulatorSet, Platform],
) -> None:
    sims, platform = rig
    readback = platform.move_to(A)
    record = platform.trigger()
    truth = sims.truth_at(record.counter)
    for field, acc in ACCURACY.items():
        target = getattr(A, field)
        assert abs(truth[field] - target) <= acc, field
        # At rest the readback is the truth plus an encoder offset within 3 sigma (+ 1 count).
        assert abs(getattr(readback, field) - truth[field]) <= 3 * NOISE[field] + 0.1, field
    assert record.readback.as_dict().keys() == readback.as_dict().keys()
    assert sims.true_pose() == pytest.approx(truth, abs=1e-6)  # at rest: nothing moved since
    frame = sims.truth_frame()
    assert list(frame.columns) == ["trigger_counter", "sim_time_s", "t_ns", *STATION_FIELDS]
    assert frame["trigger_counter"].tolist() == [record.counter]


def test_move_to_is_idempotent(rig: tuple[SimulatorSet, Platform]) -> None:
    _, platform = rig
    platform.move_to(A)
    platform.log.drain()
    again = platform.move_to(A)
    writes = [r for r in platform.log.records() if r.function_code in (5, 6, 16)]
    assert writes == []
    assert abs(again.pan_deg - A.pan_deg) <= 0.5


def test_truth_depends_on_seed_and_station_not_on_history() -> None:
    def at_b(seed: int, via_a: bool) -> tuple[dict[str, float], dict[str, float | int]]:
        with run_simulators(CFG, seed=seed) as sims, Platform(CFG.platform, ports=sims) as p:
            if via_a:
                p.move_to(A)
            p.move_to(B)
            record = p.trigger()
            readback = record.readback.as_dict()
            readback.pop("t_ns")
            return sims.truth_at(record.counter), readback

    truth, readback = at_b(3, via_a=False)
    # Bit for bit, truth and readback: what a resumed acquisition needs.
    assert at_b(3, via_a=True) == (truth, readback)
    other, _ = at_b(4, via_a=False)
    assert all(other[k] != truth[k] for k in truth)


def test_never_triggers_unless_in_position(rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = rig
    platform.move_to(A)
    box = sims.device("trigger")
    assert isinstance(box, TriggerSim)
    fired = box.counter
    platform.motion["agv"].command_move({"x_mm": 5000.0, "y_mm": -2600.0, "heading_deg": 0.0})
    with pytest.raises(NotInPositionError, match=r"^agv \(unit 1\): refusing to trigger: "):
        platform.trigger()
    assert box.counter == fired


def test_estop_mid_move_stops_everything(slow_rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = slow_rig
    lift = sims.device("lift")
    assert isinstance(lift, MotionSim)
    threading.Timer(0.05, lift.press_estop).start()
    t0 = time.monotonic()
    with pytest.raises(
        EStopError, match=r"^lift \(unit 1\): emergency stop latched; all devices stopped"
    ):
        platform.move_to(B)
    assert time.monotonic() - t0 < 1.0
    time.sleep(0.05)
    for name in ("agv", "lift", "pan", "tilt", "roll"):
        status = platform.motion[name].status()
        assert status.estop and not status.moving, name
    with pytest.raises(EStopError):
        platform.trigger()
    with pytest.raises(EStopError, match=r"reset\(\) to continue"):
        platform.move_to(B)
    platform.reset()
    platform.move_to(B)
    assert platform.trigger().counter == 1


def test_operator_estop_from_another_thread(slow_rig: tuple[SimulatorSet, Platform]) -> None:
    _, platform = slow_rig
    threading.Timer(0.15, platform.estop).start()  # e.g. the UI's stop button
    with pytest.raises(EStopError, match="emergency stop latched"):
        platform.move_to(B)


@pytest.mark.parametrize("auto_resume", [False, True])
def test_obstacle_that_clears_pauses_then_resumes(auto_resume: bool) -> None:
    base = CFG.simulator.devices["agv"]
    agv = base.model_copy(
        update={
            "obstacles": [Obstacle(at_x_mm=400.0, clear_after_s=15.0)],
            "auto_resume": auto_resume,
        }
    )
    cfg = CFG.model_copy(
        update={
            "simulator": CFG.simulator.model_copy(
                update={"devices": {**CFG.simulator.devices, "agv": agv}}
            )
        }
    )
    with run_simulators(cfg, seed=2) as sims, Platform(cfg.platform, ports=sims) as platform:
        t0 = time.monotonic()
        readback = platform.move_to(A)
        elapsed = time.monotonic() - t0
        assert abs(readback.agv_x_mm - A.agv_x_mm) <= 12.0
        assert elapsed >= 15.0 / 50.0  # paused for the obstacle's 15 simulated seconds
        assert starts_sent(platform.log, platform, "agv") == (1 if auto_resume else 2)
        assert platform.trigger().counter == 1


def test_obstacle_that_stays_aborts_clearly() -> None:
    cfg = with_motion(CFG, obstacle_timeout_s=0.3)
    with run_simulators(cfg, seed=2) as sims, Platform(cfg.platform, ports=sims) as platform:
        sims.add_obstacle(Obstacle(at_x_mm=300.0, clear_after_s=1e9))
        t0 = time.monotonic()
        with pytest.raises(
            ObstacleTimeoutError,
            match=r"^agv \(unit 1\): obstacle did not clear within 0.3 s; move aborted at x=\d+\.\d mm y=",
        ):
            platform.move_to(A)
        assert time.monotonic() - t0 < 0.3 + 1.0
        for name in platform.motion:
            assert not platform.motion[name].status().moving, name


def test_drive_fault_is_reported(slow_rig: tuple[SimulatorSet, Platform]) -> None:
    sims, platform = slow_rig
    roll = sims.device("roll")
    assert isinstance(roll, MotionSim)
    threading.Timer(0.03, roll.inject_fault, args=(0x2310,)).start()
    with pytest.raises(
        DeviceFaultError, match=r"^roll \(unit 4\) register 0x0023: drive fault code 0x2310"
    ):
        platform.move_to(B)
    platform.reset()
    platform.move_to(B)


def test_move_timeout_names_the_late_device() -> None:
    # In real time (time_scale 1) the 5 m drive takes seconds, so it cannot have finished by
    # the first poll even when a loaded machine delays that poll (at 50x it once had).
    cfg = with_motion(quick_config(time_scale=1.0), move_timeout_s=0.05)
    with run_simulators(cfg) as sims, Platform(cfg.platform, ports=sims) as platform:
        with pytest.raises(
            MotionTimeoutError, match=r"^agv \(unit 1\): not in position after 0.05 s"
        ):
            platform.move_to(Station(5000.0, 0.0, 0.0, 450.0, 0.0, 0.0, 0.0))


def test_stations_from_planner_rows_and_bad_input(rig: tuple[SimulatorSet, Platform]) -> None:
    _, platform = rig
    row = {
        "station_id": 3,
        "agv_x_mm": 10.0,
        "agv_y_mm": 0.0,
        "agv_heading_deg": 0.0,
        "lift_mm": 600.0,
        "yaw_deg": 90.0,
        "pitch_deg": 0.0,
        "roll_deg": 90.0,
    }
    assert Station.from_mapping(row) == Station(10.0, 0.0, 0.0, 600.0, 90.0, 0.0, 90.0)
    with pytest.raises(InputError, match=r"station is missing \['roll_deg'\]"):
        Station.from_mapping({k: v for k, v in row.items() if k != "roll_deg"})
    with pytest.raises(InputError, match="not a finite number"):
        Station.from_mapping({**row, "yaw_deg": float("nan")})
    platform.log.drain()
    with pytest.raises(InputError, match=r"lift.height_mm = 3000 is outside the travel range"):
        platform.move_to({**row, "lift_mm": 3000.0})
    assert not platform.log.records()


def test_device_log_table(rig: tuple[SimulatorSet, Platform]) -> None:
    _, platform = rig
    platform.move_to(A)
    platform.trigger()
    frame = DeviceLog.to_frame(platform.log.drain())
    assert list(frame.columns) == list(DeviceLog.COLUMNS)
    assert str(frame["t_ns"].dtype) == "int64" and str(frame["duration_ns"].dtype) == "int64"
    assert set(frame["device"]) == {"agv", "lift", "pan", "tilt", "roll", "trigger"}
    assert set(frame["outcome"]) <= {"ok", "late"}  # late: a >50 ms stall on a loaded machine
    assert frame["t_ns"].is_monotonic_increasing
    assert all(len(h) >= 16 for h in frame["request_hex"]) and all(
        len(h) >= 10 for h in frame["response_hex"]
    )
    assert len(platform.log) == 0


def test_random_faults_on_every_wire_do_not_change_the_result() -> None:
    rates = FaultRates(
        drop=0.03, corrupt=0.03, delay=0.02, duplicate=0.03, wrong_unit=0.02, delay_s=0.08
    )
    relay = CFG.simulator.relay.model_copy(update={"requests": rates, "responses": rates})
    noisy = CFG.model_copy(update={"simulator": CFG.simulator.model_copy(update={"relay": relay})})
    truths = []
    for cfg in (CFG, noisy):
        with run_simulators(cfg, seed=8) as sims, Platform(cfg.platform, ports=sims) as platform:
            for station in (A, B, A):
                platform.move_to(station)
                platform.trigger()
            frame = sims.truth_frame()
            assert frame["trigger_counter"].tolist() == [1, 2, 3]
            truths.append(frame[list(STATION_FIELDS)].to_numpy())
            outcomes = set(DeviceLog.to_frame(platform.log.records())["outcome"])
            if cfg is noisy:
                assert {"timeout", "crc_error"} <= outcomes
    assert (truths[0] == truths[1]).all()
