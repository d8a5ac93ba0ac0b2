"""Motion profiles of the simulated axes: speed- and acceleration-limited travel, then settling.

A profile is a list of constant-acceleration segments along one path coordinate `s` (mm or
deg). A move from rest to rest is a trapezoid (or a triangle when the distance is too short to
reach the speed limit); a stop decelerates at the acceleration limit from the current velocity.
Multi-coordinate groups (the AGV's x and y) travel a straight line: `s` is the distance along it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Segment:
    """Constant acceleration `a` for `dt` seconds starting at time `t0` at (`s0`, `v0`)."""

    t0: float
    s0: float
    v0: float
    a: float
    dt: float

    def at(self, t: float) -> tuple[float, float]:
        tau = min(max(t - self.t0, 0.0), self.dt)
        return self.s0 + self.v0 * tau + 0.5 * self.a * tau * tau, self.v0 + self.a * tau


@dataclass(frozen=True)
class Profile:
    """Piecewise constant-acceleration motion; before t0 it sits at s0, after the end at s_end."""

    t0: float
    s0: float
    segments: tuple[Segment, ...] = ()

    @property
    def t_end(self) -> float:
        return self.segments[-1].t0 + self.segments[-1].dt if self.segments else self.t0

    @property
    def s_end(self) -> float:
        return self.at(self.t_end)[0]

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time `t`."""
        if not self.segments or t <= self.t0:
            return (self.s0, self.segments[0].v0 if self.segments else 0.0)
        for seg in self.segments:
            if t < seg.t0 + seg.dt:
                return seg.at(t)
        s, _ = self.segments[-1].at(t)
        return s, 0.0

    def moving(self, t: float) -> bool:
        return t < self.t_end


def travel_time(distance: float, v_max: float, a_max: float) -> float:
    """Rest-to-rest time over `distance` with speed limit `v_max` and acceleration `a_max`."""
    d = abs(distance)
    if d == 0.0:
        return 0.0
    if d <= v_max * v_max / a_max:
        return 2.0 * math.sqrt(d / a_max)
    return d / v_max + v_max / a_max


def plan_move(t0: float, s0: float, s1: float, v_max: float, a_max: float) -> Profile:
    """Rest-to-rest trapezoid (or triangle) from `s0` to `s1`."""
    if v_max <= 0 or a_max <= 0:
        raise ValueError("speed and acceleration limits must be positive")
    d = s1 - s0
    sign = 1.0 if d >= 0 else -1.0
    dist = abs(d)
    if dist == 0.0:
        return Profile(t0, s0)
    if dist <= v_max * v_max / a_max:
        t_acc = math.sqrt(dist / a_max)
        v_peak = a_max * t_acc
        acc = Segment(t0, s0, 0.0, sign * a_max, t_acc)
        s_mid = s0 + sign * 0.5 * dist
        dec = Segment(t0 + t_acc, s_mid, sign * v_peak, -sign * a_max, t_acc)
        return Profile(t0, s0, (acc, dec))
    t_acc = v_max / a_max
    d_acc = 0.5 * v_max * t_acc
    t_cruise = (dist - 2 * d_acc) / v_max
    acc = Segment(t0, s0, 0.0, sign * a_max, t_acc)
    cruise = Segment(t0 + t_acc, s0 + sign * d_acc, sign * v_max, 0.0, t_cruise)
    dec = Segment(t0 + t_acc + t_cruise, s1 - sign * d_acc, sign * v_max, -sign * a_max, t_acc)
    return Profile(t0, s0, (acc, cruise, dec))


def plan_stop(t0: float, s0: float, v0: float, a_max: float) -> Profile:
    """Decelerate from velocity `v0` at `s0` to rest at the acceleration limit."""
    if v0 == 0.0:
        return Profile(t0, s0)
    dt = abs(v0) / a_max
    return Profile(t0, s0, (Segment(t0, s0, v0, -math.copysign(a_max, v0), dt),))


def settle_offset(t_since_end: float, amplitude: float, settle_s: float) -> float:
    """Damped oscillation after arrival: `amplitude` at arrival, exactly 0 from `settle_s` on.

    The linear window makes the pose at rest exactly the final pose, so the truth recorded at a
    trigger does not depend on how long after settling the trigger came (resume determinism).
    """
    if t_since_end < 0.0 or settle_s <= 0.0 or amplitude == 0.0 or t_since_end >= settle_s:
        return 0.0
    x = t_since_end / settle_s
    return amplitude * math.exp(-4.0 * x) * math.cos(2.0 * math.pi * 3.0 * x) * (1.0 - x)
