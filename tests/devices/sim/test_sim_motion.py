"""The motion simulator on its own (no ptys): replies are consistent snapshots of one instant."""

from __future__ import annotations

from devices.registers import MotionMap, encode_value
from devices.sim.config import Obstacle
from devices.sim.motion import MotionSim
from devices.sim.simulator_set import quick_config


class ScriptedClock:
    """Returns `t`, or the next queued reading while there is one."""

    def __init__(self) -> None:
        self.t = 0.0
        self.queue: list[float] = []

    def now(self) -> float:
        return self.queue.pop(0) if self.queue else self.t

    def hold(self, name: str, until_s: float) -> None:
        """The scripted time does not stop for idle devices (`SimClock.hold`)."""

    def release(self, name: str) -> None:
        """Nor wait to be looked at (`SimClock.release`)."""


def _agv(clock: ScriptedClock) -> tuple[MotionSim, MotionMap]:
    cfg = quick_config(time_scale=1.0)
    rmap = cfg.platform.register_maps[cfg.platform.devices["agv"].register_map]
    assert isinstance(rmap, MotionMap)
    params = cfg.simulator.devices["agv"].model_copy(
        update={"obstacles": [Obstacle(at_s=1.0, clear_after_s=5.0)], "auto_resume": True}
    )
    return MotionSim("agv", rmap, params, clock, seed=0), rmap  # type: ignore[arg-type]  # duck clock


def _write(sim: MotionSim, rmap: MotionMap, reg_name: str, value: float) -> None:
    section, key = reg_name.split(".")
    reg = getattr(rmap, section)[key]
    sim.write(reg.address, encode_value(reg, value, rmap.word_order))


def _status(sim: MotionSim, rmap: MotionMap) -> dict[str, bool]:
    word = sim.read("input", rmap.status.address, 1)[0]
    bits = rmap.status_bits
    assert bits.obstacle is not None
    return {
        "moving": bool(word >> bits.moving & 1),
        "obstacle": bool(word >> bits.obstacle & 1),
        "in_position": bool(word >> bits.in_position & 1),
    }


def test_obstacle_clearing_and_auto_resume_are_seen_together() -> None:
    # Once a reply read the clock a second time after applying the events: a poll straddling
    # the clearing showed the obstacle gone but the auto-resume not yet applied (neither moving
    # nor blocked nor in position), and the platform sent a second start.
    clock = ScriptedClock()
    sim, rmap = _agv(clock)
    _write(sim, rmap, "speeds.linear_mm_s", 500.0)
    _write(sim, rmap, "speeds.angular_deg_s", 10.0)
    _write(sim, rmap, "targets.x_mm", 5000.0)
    sim.write(rmap.command.address, [rmap.commands.start])
    clock.t = 3.0  # blocked since 1.0 s, until 6.0 s
    assert _status(sim, rmap) == {"moving": False, "obstacle": True, "in_position": False}
    clock.queue = [5.999, 6.001]  # the clock moves on within one request
    seen = _status(sim, rmap)
    assert seen["obstacle"] or seen["moving"], seen
    clock.t = 6.5
    assert _status(sim, rmap) == {"moving": True, "obstacle": False, "in_position": False}
