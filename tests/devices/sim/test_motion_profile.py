"""Motion profiles: travel time from speed and acceleration limits, stops, settling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from devices.sim.motion_profile import plan_move, plan_stop, settle_offset, travel_time


@pytest.mark.parametrize(
    ("dist", "v", "a", "expected"),
    [
        (1000.0, 500.0, 300.0, 1000 / 500 + 500 / 300),  # trapezoid: d/v + v/a
        (100.0, 500.0, 300.0, 2 * math.sqrt(100 / 300)),  # triangle: never reaches v
        (-90.0, 30.0, 60.0, 90 / 30 + 30 / 60),
        (0.0, 1.0, 1.0, 0.0),
    ],
)
def test_travel_time_matches_closed_form(dist: float, v: float, a: float, expected: float) -> None:
    assert travel_time(dist, v, a) == pytest.approx(expected)
    prof = plan_move(2.0, 10.0, 10.0 + dist, v, a)
    assert prof.t_end - 2.0 == pytest.approx(expected)
    assert prof.s_end == pytest.approx(10.0 + dist)


def test_profile_respects_limits_and_is_continuous() -> None:
    prof = plan_move(0.0, 0.0, 1000.0, 500.0, 300.0)
    t = np.linspace(-0.1, prof.t_end + 0.1, 4001)
    s, v = np.array([prof.at(x) for x in t]).T
    assert np.all(np.abs(v) <= 500.0 + 1e-9)
    assert np.all(np.abs(np.diff(v)) / np.diff(t) <= 300.0 + 1e-6)
    assert np.all(np.diff(s) >= -1e-12)  # monotonic
    assert np.max(np.abs(np.diff(s))) < 500.0 * (t[1] - t[0]) + 1e-9
    assert s[0] == 0.0 and s[-1] == pytest.approx(1000.0)


def test_stop_decelerates_at_the_limit() -> None:
    stop = plan_stop(1.0, 50.0, -20.0, 40.0)
    assert stop.t_end == pytest.approx(1.5)
    assert stop.s_end == pytest.approx(50.0 - 20.0 * 0.5 / 2)
    assert stop.at(5.0) == (pytest.approx(45.0), 0.0)


def test_settling_decays_within_settle_time() -> None:
    assert settle_offset(0.0, 2.0, 1.0) == pytest.approx(2.0)
    assert abs(settle_offset(0.5, 2.0, 1.0)) < 0.15 * 2.0
    assert settle_offset(1.0, 2.0, 1.0) == 0.0 == settle_offset(7.0, 2.0, 1.0)  # exactly at rest
    assert settle_offset(-0.1, 2.0, 1.0) == 0.0
    assert abs(settle_offset(0.999, 2.0, 1.0)) < 1e-3 * 2.0  # continuous into rest
