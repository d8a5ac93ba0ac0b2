"""Path planning model (paper §3.1): stations, detection attitudes, route and coverage.

Geometry. The platform's rotation centre keeps a perpendicular distance ``standoff_mm`` from
the design plane; the rig's optical axis (the bisector of the two cameras) is horizontal and
turned ``axis_angle_deg`` (45) from the panel normal, towards +x or -x ("look"). The paper's
two detection attitudes are read as: *horizontal* = baseline horizontal; *vertical* = the
rig turned 90 deg about its optical axis (baseline vertical), so the axis "still keeps 45 deg
to the normal" and the images are rolled by 90 deg, which decorrelates the interior
orientation in the adjustment.

Stations. Along the antenna, a horizontal view covers x from ``standoff * tan(axis - hfov/2)``
to ``standoff * tan(min(axis + hfov/2, max_incidence))`` ahead of the rig. AGV stops are
spaced by ``(1 - overlap)`` of that footprint from ``-near`` to ``length + near`` so that both
ends are seen from both sides. At every stop and lift height, each attitude looks both ways;
a view that sees fewer than ``min_targets_per_image`` targets (or ``min_coded_per_image``
coded ones) in either camera is dropped.
Lift heights: enough to cover the panel's width at the axis point, centred on it.

Route (`route`): stations sharing an AGV stop are taken together; the stops are ordered by
nearest neighbour + 2-opt (open path from the AGV's start position), and the shots at a stop
so that the platform and lift move least. ``naive_route_length_mm`` is the AGV travel of the
order in which stations are generated (attitude, look, height, then x): the baseline.

Coverage (`plan_coverage`): which targets each image sees, and the rejection of a plan that
does not see every target in ``min_images`` images from ``min_stations`` stations with a
``min_angle_deg`` intersection angle.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import Field, model_validator

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.geometry.kinematics import PlatformMount, world_from_rig
from ivmp_core.params import Params
from ivmp_core.planning.plan_coverage import coverage_table, reject_if_uncovered, view_visibility
from ivmp_core.planning.route import (  # noqa: F401 (route_length_mm re-exported)
    order_shots,
    path_order,
    route_length_mm,
    shot_cost,
    travel_mm,
)
from ivmp_core.simulation.scene import Scene

Attitude = Literal["horizontal", "vertical", "rolled"]
# Roll of the rig about its optical axis per attitude; "rolled" (45 deg) is network design's
# third attitude (`network_design`), never in the paper's default plan.
ROLL_DEG = {"horizontal": 0.0, "vertical": 90.0, "rolled": 45.0}

LIFT_LIMITS_MM = (450.0, 2500.0)
PLATFORM_SPEED_LIMITS_DEG_S = (0.05, 30.0)


class PlanParams(Params):
    """``[plan]`` parameters; lift and platform limits default to the paper's hardware."""

    standoff_mm: float = Field(default=2500.0, gt=0.0)
    axis_angle_deg: float = Field(default=45.0, ge=0.0, lt=90.0)
    overlap: float = Field(default=0.6, ge=0.0, lt=1.0)
    attitudes: tuple[Attitude, ...] = ("horizontal", "vertical")
    lift_heights_mm: tuple[float, ...] | None = None
    n_lift_heights: int | None = Field(default=None, ge=1, le=20)
    """None: as many heights as cover the panel's width (the paper's); more: network design."""
    extra_axis_angles_deg: tuple[float, ...] = ()
    """Further convergence sets: every stop also looks at these axis angles (network design)."""
    lift_range_mm: tuple[float, float] = LIFT_LIMITS_MM
    yaw_range_deg: tuple[float, float] = (-180.0, 180.0)
    pitch_range_deg: tuple[float, float] = (-60.0, 60.0)
    roll_range_deg: tuple[float, float] = (-95.0, 95.0)
    platform_speed_deg_s: float = Field(default=10.0, ge=0.05, le=30.0)
    lift_speed_mm_s: float = Field(default=100.0, gt=0.0)
    agv_speed_mm_s: float = Field(default=500.0, gt=0.0)
    settle_s: float = Field(default=2.0, ge=0.0)
    max_incidence_deg: float = Field(default=65.0, gt=0.0, lt=90.0)
    max_range_mm: float = Field(default=9000.0, gt=0.0)
    border_px: float = Field(default=60.0, ge=0.0)
    min_targets_per_image: int = Field(default=8, ge=1)
    min_coded_per_image: int = Field(default=0, ge=0)
    min_images: int = Field(default=4, ge=1)
    min_stations: int = Field(default=2, ge=1)
    min_angle_deg: float = Field(default=30.0, ge=0.0, le=180.0)
    start_x_mm: float | None = None
    start_y_mm: float | None = None
    # Network design (`design_search`): the paper's plan unless a target is given.
    target_flatness_u_mm: float | None = Field(default=None, allow_inf_nan=False)
    max_campaign_s: float = Field(default=14400.0, gt=0.0, allow_inf_nan=False)
    design_moves: tuple[str, ...] = ()
    """What the design added to the paper's plan, in order (`design_search.MOVES`)."""

    @model_validator(mode="after")
    def _check(self) -> PlanParams:
        lo, hi = self.lift_range_mm
        if not lo < hi:
            raise ValueError("lift_range_mm must be (low, high) with low < high")
        if lo < LIFT_LIMITS_MM[0] or hi > LIFT_LIMITS_MM[1]:
            raise ValueError(f"lift_range_mm must lie within the slide's {LIFT_LIMITS_MM} mm")
        if not self.attitudes:
            raise ValueError("attitudes must name at least one detection attitude")
        if any(not 0.0 < a < 90.0 for a in self.extra_axis_angles_deg):
            raise ValueError("extra_axis_angles_deg must lie strictly between 0 and 90 deg")
        return self


@dataclass(frozen=True)
class Plan:
    """A planned acquisition; tables documented in `plan_stations`."""

    stations: pd.DataFrame
    images: pd.DataFrame
    coverage: pd.DataFrame
    route_length_mm: float
    naive_route_length_mm: float


def footprint_mm(rig: Rig, params: PlanParams) -> tuple[float, float]:
    """Near and far x offsets (mm, along the look direction) covered by a horizontal view."""
    half = np.arctan2(rig.main.width_px / 2.0, rig.main.fx_px)
    a = np.radians(params.axis_angle_deg)
    far_angle = min(a + half, np.radians(params.max_incidence_deg))
    near_angle = a - half
    if near_angle >= far_angle:
        raise InputError(
            f"axis angle {params.axis_angle_deg} deg minus half the field of view "
            f"({np.degrees(half):.1f} deg) exceeds the {params.max_incidence_deg} deg incidence limit: "
            "no target can be seen well enough"
        )
    return params.standoff_mm * np.tan(near_angle), params.standoff_mm * np.tan(far_angle)


def lift_heights(scene: Scene, rig: Rig, params: PlanParams) -> list[float]:
    if params.lift_heights_mm is not None:
        heights = list(params.lift_heights_mm)
    else:
        ant = scene.params.antenna
        axis_range = params.standoff_mm / np.cos(np.radians(params.axis_angle_deg))
        extent = 2.0 * axis_range * rig.main.height_px / 2.0 / rig.main.fy_px
        n = int(np.ceil(ant.width_mm / extent))
        n = max(n, params.n_lift_heights or n)
        heights = [ant.bottom_mm + ant.width_mm * (k + 0.5) / n for k in range(n)]
    lo, hi = params.lift_range_mm
    bad = [h for h in heights if not lo <= h <= hi]
    if bad and params.lift_heights_mm is not None:
        raise InputError(f"lift height {bad[0]:.0f} mm outside the lift range {lo:.0f}-{hi:.0f} mm")
    return [float(np.clip(h, lo, hi)) for h in heights]


def _attitude_angles(
    attitude: str, look: int, params: PlanParams, axis_deg: float | None = None
) -> tuple[float, float, float]:
    yaw = 90.0 - look * (params.axis_angle_deg if axis_deg is None else axis_deg)
    roll = ROLL_DEG[attitude]
    for name, value, (lo, hi) in (
        ("yaw", yaw, params.yaw_range_deg),
        ("roll", roll, params.roll_range_deg),
        ("pitch", 0.0, params.pitch_range_deg),
    ):
        if not lo <= value <= hi:
            raise InputError(
                f"{attitude} attitude needs {name} {value:.1f} deg, outside {lo}..{hi} deg"
            )
    return yaw, 0.0, roll


def plan_stations(
    scene: Scene, rig: Rig, params: PlanParams, mount: PlatformMount | None = None
) -> Plan:
    """Plan the stations, their route and the predicted coverage (pure, deterministic).

    Returns a `Plan` whose tables are:

    - ``stations`` (route order): ``station_id, stop_id`` int64; ``attitude`` str
      ('horizontal'|'vertical'); ``look`` str ('+x'|'-x'); ``agv_x_mm, agv_y_mm,
      agv_heading_deg, lift_mm, yaw_deg, pitch_deg, roll_deg, travel_mm, move_s`` float64;
      ``n_main, n_assistant, generation_index`` int64.
    - ``images``: ``image_id`` str (``s{station:03d}_{camera}``), ``station_id`` int64,
      ``camera`` str ('main'|'assistant'), ``n_targets, n_coded`` int64.
    - ``coverage``: ``target_id`` int64, ``kind`` str, ``n_images, n_stations, n_stops``
      int64, ``best_angle_deg, min_incidence_deg`` float64, ``covered`` bool.

    Raises:
        InputError: with the reason when the geometry cannot cover every target as required.
    """
    mount = mount or PlatformMount()
    near, far = footprint_mm(rig, params)
    ant = scene.params.antenna
    spacing = (far - near) * (1.0 - params.overlap)
    x_a, x_b = -near, ant.length_mm + near
    n_stops = int(np.ceil((x_b - x_a) / spacing)) + 1
    xs = np.linspace(x_a, x_b, n_stops)
    agv_y = -params.standoff_mm - mount.mast_y_mm
    heights = lift_heights(scene, rig, params)

    rows = []
    for attitude, axis_deg, look in itertools.product(
        params.attitudes, (params.axis_angle_deg, *params.extra_axis_angles_deg), (1, -1)
    ):
        yaw, pitch, roll = _attitude_angles(attitude, look, params, axis_deg)
        for h in heights:
            for k, x in enumerate(xs):
                pose = world_from_rig(x - mount.mast_x_mm, agv_y, 0.0, h, yaw, pitch, roll, mount)
                vis = view_visibility(scene, rig, pose, params)
                nm, na = int(vis["main"].sum()), int(vis["assistant"].sum())
                if min(nm, na) < params.min_targets_per_image:
                    continue
                n_coded = [int((vis[c] & (scene.code_id > 0)).sum()) for c in CAMERAS]
                if min(n_coded) < params.min_coded_per_image:
                    continue
                rows.append(
                    dict(
                        stop=k,
                        attitude=attitude,
                        look="+x" if look > 0 else "-x",
                        agv_x_mm=x - mount.mast_x_mm,
                        agv_y_mm=agv_y,
                        agv_heading_deg=0.0,
                        lift_mm=h,
                        yaw_deg=yaw,
                        pitch_deg=pitch,
                        roll_deg=roll,
                        n_main=nm,
                        n_assistant=na,
                        vis=vis,
                    )
                )
    if not rows:
        raise InputError(
            f"no station sees {params.min_targets_per_image} targets: standoff {params.standoff_mm:.0f} mm "
            f"and axis {params.axis_angle_deg} deg do not frame the {ant.length_mm:.0f} x {ant.width_mm:.0f} mm antenna"
        )
    for i, r in enumerate(rows):
        r["generation_index"] = i

    stops = sorted({r["stop"] for r in rows})
    stop_xy = np.array([[xs[s] - mount.mast_x_mm, agv_y] for s in stops])
    start = np.array(
        [
            params.start_x_mm if params.start_x_mm is not None else stop_xy[:, 0].min(),
            params.start_y_mm if params.start_y_mm is not None else agv_y,
        ]
    )
    ordered: list[dict] = []
    prev: tuple[float, ...] | None = None
    for new_stop, s_idx in enumerate(path_order(stop_xy, start)):
        here = [i for i, r in enumerate(rows) if r["stop"] == stops[s_idx]]
        keys = [(r["lift_mm"], r["yaw_deg"], r["pitch_deg"], r["roll_deg"]) for r in rows]
        for i in order_shots(here, keys, prev, params):
            ordered.append({**rows[i], "stop_id": new_stop})
            prev = keys[i]

    # Travel and time from the previous station (the first from the start position).
    here_xy, here_key = start, None
    for r in ordered:
        xy = np.array([r["agv_x_mm"], r["agv_y_mm"]])
        key = (r["lift_mm"], r["yaw_deg"], r["pitch_deg"], r["roll_deg"])
        r["travel_mm"] = float(np.linalg.norm(xy - here_xy))
        r["move_s"] = (
            r["travel_mm"] / params.agv_speed_mm_s
            + (shot_cost(here_key, key, params) if here_key else 0.0)
            + params.settle_s
        )
        here_xy, here_key = xy, key

    coverage = coverage_table(scene, rig, ordered, mount)
    reject_if_uncovered(scene, coverage, params)

    stations = pd.DataFrame(
        {
            "station_id": np.arange(len(ordered), dtype=np.int64),
            "stop_id": np.array([r["stop_id"] for r in ordered], dtype=np.int64),
            "attitude": pd.array([r["attitude"] for r in ordered], dtype=str),
            "look": pd.array([r["look"] for r in ordered], dtype=str),
            **{
                c: np.array([r[c] for r in ordered], dtype=float)
                for c in (
                    "agv_x_mm",
                    "agv_y_mm",
                    "agv_heading_deg",
                    "lift_mm",
                    "yaw_deg",
                    "pitch_deg",
                    "roll_deg",
                    "travel_mm",
                    "move_s",
                )
            },
            **{
                c: np.array([r[c] for r in ordered], dtype=np.int64)
                for c in ("n_main", "n_assistant", "generation_index")
            },
        }
    )
    coded = scene.code_id > 0
    img_rows = [
        (f"s{i:03d}_{cam}", i, cam, int(r["vis"][cam].sum()), int((r["vis"][cam] & coded).sum()))
        for i, r in enumerate(ordered)
        for cam in CAMERAS
    ]
    images = pd.DataFrame(
        {
            "image_id": pd.array([r[0] for r in img_rows], dtype=str),
            "station_id": np.array([r[1] for r in img_rows], dtype=np.int64),
            "camera": pd.array([r[2] for r in img_rows], dtype=str),
            "n_targets": np.array([r[3] for r in img_rows], dtype=np.int64),
            "n_coded": np.array([r[4] for r in img_rows], dtype=np.int64),
        }
    )
    naive = sorted(ordered, key=lambda r: r["generation_index"])
    return Plan(
        stations=stations,
        images=images,
        coverage=coverage,
        route_length_mm=route_length_mm(stations, start),
        naive_route_length_mm=travel_mm([(r["agv_x_mm"], r["agv_y_mm"]) for r in naive], start),
    )


def planned_pose(station: Mapping[str, Any], mount: PlatformMount | None = None) -> np.ndarray:
    """``world_from_rig`` (4x4, mm) of a ``stations`` row as planned (dict or Series).

    For a real or simulated acquisition pass the *achieved* readbacks to
    `ivmp_core.geometry.kinematics.world_from_rig` instead.
    """
    return world_from_rig(
        float(station["agv_x_mm"]),
        float(station["agv_y_mm"]),
        float(station["agv_heading_deg"]),
        float(station["lift_mm"]),
        float(station["yaw_deg"]),
        float(station["pitch_deg"]),
        float(station["roll_deg"]),
        mount or PlatformMount(),
    )
