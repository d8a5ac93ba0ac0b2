"""The route of a plan (paper section 3.1): the order of the AGV stops and of the shots at a stop.

The stops are ordered by nearest neighbour + 2-opt as an open path from the AGV's start
position; the shots at a stop so that the platform and the lift move least (every order of up
to 6 shots is tried, more are sorted by lift height and angles). `route_length_mm` is the AGV
travel of an ordered station table.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

if TYPE_CHECKING:
    from ivmp_core.planning.path_plan import PlanParams


def path_order(points: np.ndarray, start: np.ndarray) -> list[int]:
    """Open path through ``points`` (K, 2) from ``start``: nearest neighbour, then 2-opt."""
    k = len(points)
    left = list(range(k))
    order: list[int] = []
    here = start
    while left:
        nxt = min(left, key=lambda i: (float(np.linalg.norm(points[i] - here)), i))
        order.append(nxt)
        left.remove(nxt)
        here = points[nxt]
    nodes = np.vstack([start[None, :], points])
    path = [0] + [i + 1 for i in order]

    def d(i: int, j: int) -> float:
        return float(np.linalg.norm(nodes[path[i]] - nodes[path[j]]))

    improved = True
    while improved:
        improved = False
        for i in range(0, len(path) - 2):
            for j in range(i + 2, len(path)):
                # Reverse path[i+1..j]; the tail j+1 may be absent (open path).
                before = d(i, i + 1) + (d(j, j + 1) if j + 1 < len(path) else 0.0)
                after = d(i, j) + (d(i + 1, j + 1) if j + 1 < len(path) else 0.0)
                if after < before - 1e-9:
                    path[i + 1 : j + 1] = path[i + 1 : j + 1][::-1]
                    improved = True
    return [p - 1 for p in path[1:]]


def shot_cost(a: tuple[float, ...], b: tuple[float, ...], params: PlanParams) -> float:
    """Seconds to go from shot a to shot b at one stop (lift, yaw, pitch, roll)."""
    rot = max(abs(b[i] - a[i]) for i in (1, 2, 3)) / params.platform_speed_deg_s
    return max(rot, abs(b[0] - a[0]) / params.lift_speed_mm_s)


def order_shots(
    shots: list[int],
    keys: Sequence[tuple[float, ...]],
    prev: tuple[float, ...] | None,
    params: PlanParams,
) -> list[int]:
    """``shots`` (indices into ``keys``: lift, yaw, pitch, roll) in the order that moves least
    from ``prev``."""

    def cost(seq: tuple[int, ...]) -> float:
        c, here = 0.0, prev
        for s in seq:
            if here is not None:
                c += shot_cost(here, keys[s], params)
            here = keys[s]
        return c

    if len(shots) <= 6:
        return list(min(itertools.permutations(shots), key=lambda s: (cost(tuple(s)), tuple(s))))
    return sorted(shots, key=lambda s: keys[s])


def travel_mm(points: list[tuple[float, float]], start: np.ndarray) -> float:
    """Length (mm) of the polyline from ``start`` through ``points`` (x, y mm)."""
    p = np.vstack([start[None, :], np.asarray(points, float).reshape(-1, 2)])
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def route_length_mm(stations: pd.DataFrame, start_xy_mm: np.ndarray | None = None) -> float:
    """AGV travel (mm) visiting ``stations`` rows in their order, from ``start_xy_mm`` if given."""
    pts = list(zip(stations["agv_x_mm"], stations["agv_y_mm"], strict=True))
    start = np.asarray(start_xy_mm if start_xy_mm is not None else pts[0], float)
    return travel_mm(pts, start)
