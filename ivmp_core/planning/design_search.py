"""Design a plan to a requested flatness uncertainty: greedy, most uncertainty per second.

Starting from the paper's plan, each round tries every move in `MOVES` on the current design,
predicts the result (`network_design.panel_covariance`: the adjustment's covariance of the
planned network with the calibration's, and its flatness Monte Carlo,
`network_design.monte_carlo_u_mm`) and its campaign time (`campaign_time`), and keeps the
move that buys the largest drop of the predicted flatness uncertainty per second of extra
campaign. Lazy greedy: a move's gain from an earlier round is kept and only the move on top is
evaluated afresh until a fresh gain beats every stale one (gains shrink as the design grows).

Ranking by the Monte Carlo's u itself: every candidate is drawn with the same seed through its
covariance's symmetric square root, so two candidates' u differ by their covariances, not by
their draws' noise (common random numbers). The ranking used to be a fast score (RMS normal
sigma after a plane) scaled to u on the paper's plan; it does not see which modes the flatness
feels, and undervalued the plate views, which shrink the calibration-driven bending the
figure is most sensitive to. To 0.003 mm on the default scene it took 230 stations and 24
plate views (predicted 0.0028 mm, 1104 s of campaign); ranked by u, 118 stations and 32 views
(0.0028 mm, 973 s): half the images, 12 % less time. To 0.002 mm both take 456 stations (2820
and 2900 s: the greedy order differs, not the reach).

Moves (the operator's options in classic network design):

- ``more_stops``: AGV stops spaced closer (``overlap`` + 0.1, up to 0.9);
- ``lift_height``: one more lift height (rows of stations across the panel);
- ``rolled_attitude``: a third attitude, the rig rolled 45 deg about its optical axis;
- ``convergence_30``, ``convergence_55``: a further set of views at another axis angle;
- ``plate_views``: 8 more calibration plate views (up to the campaign's 60).

A design is the paper's parameters plus the moves in order (``plan.design_moves``), so the plan
stage rebuilds it exactly and records, per station, the move that first brought it in.

The ranking's covariance is the pose-eliminated form (`reduced_covariance`, equal to the dense
one to round-off); the Monte Carlo's is the dense one (`network_design.panel_covariance`). With
``calibration_mode = "self"`` the rig calibrates itself: no plate views are timed or added.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.planning.campaign_time import CampaignKinematics, campaign_time
from ivmp_core.planning.network_design import (
    PredictionParams,
    expected_calibration_covariance,
    monte_carlo_u_mm,
    panel_covariance,
    plate_dot_sigma_px,
    predict,
)
from ivmp_core.planning.path_plan import Plan, PlanParams, lift_heights, plan_stations, planned_pose
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.scene import Scene

MOVES = (
    "more_stops",
    "lift_height",
    "rolled_attitude",
    "convergence_30",
    "convergence_55",
    "plate_views",
)
REASONS = {
    "more_stops": "more AGV stops",
    "lift_height": "another lift height",
    "rolled_attitude": "third attitude (rolled 45 deg)",
    "convergence_30": "views at a 30 deg axis angle",
    "convergence_55": "views at a 55 deg axis angle",
    "plate_views": "more calibration plate views",
}
DEFAULT_REASON = "paper's plan"
MAX_PLATE_VIEWS = 60


def apply_move(
    scene: Scene, rig: Rig, params: PlanParams, views: ViewParams, move: str
) -> tuple[PlanParams, ViewParams] | None:
    """The design after ``move``, or None when the platform's limits leave no room for it."""
    if move == "more_stops":
        if params.overlap >= 0.89:
            return None
        return params.model_copy(update={"overlap": min(0.9, params.overlap + 0.1)}), views
    if move == "lift_height":
        n = len(lift_heights(scene, rig, params))
        if n >= 20 or params.lift_heights_mm is not None:
            return None
        return params.model_copy(update={"n_lift_heights": n + 1}), views
    if move == "rolled_attitude":
        if "rolled" in params.attitudes:
            return None
        return params.model_copy(update={"attitudes": (*params.attitudes, "rolled")}), views
    if move.startswith("convergence_"):
        angle = float(move.split("_")[1])
        if angle in params.extra_axis_angles_deg or angle == params.axis_angle_deg:
            return None
        extra = (*params.extra_axis_angles_deg, angle)
        return params.model_copy(update={"extra_axis_angles_deg": extra}), views
    if move == "plate_views":
        if views.n_views >= MAX_PLATE_VIEWS:
            return None
        return params, views.model_copy(update={"n_views": min(MAX_PLATE_VIEWS, views.n_views + 8)})
    raise InputError(f"unknown design move {move!r}; known: {', '.join(MOVES)}")


def replay_design(
    scene: Scene, rig: Rig, params: PlanParams, views: ViewParams
) -> tuple[Plan, ViewParams, list[str]]:
    """The plan of ``params`` (its ``design_moves`` applied in order to the rest) and why each
    station is in it (the first move whose plan contains its pose, else the paper's plan).

    ``views`` is the campaign as designed (plate-view moves already in it, as the calibrate
    stage runs it); it is returned unchanged."""
    base = params.model_copy(update={"design_moves": ()})
    plan = plan_stations(scene, rig, base)
    reason_of = {_key(r): DEFAULT_REASON for r in plan.stations.itertuples()}
    cur = base
    for move in params.design_moves:
        if move == "plate_views":  # already in ``views``
            continue
        step = apply_move(scene, rig, cur, views, move)
        if step is None:
            raise InputError(f"design move {move!r} is beyond the platform's limits here")
        cur = step[0]
        plan = plan_stations(scene, rig, cur)
        for r in plan.stations.itertuples():
            reason_of.setdefault(_key(r), REASONS[move])
    reasons = [reason_of.get(_key(r), DEFAULT_REASON) for r in plan.stations.itertuples()]
    return plan, views, reasons


def _key(row: object) -> tuple[float, ...]:
    return tuple(
        round(float(getattr(row, c)), 1)
        for c in ("agv_x_mm", "lift_mm", "yaw_deg", "pitch_deg", "roll_deg")
    )


def poses_of(stations: pd.DataFrame) -> dict[int, np.ndarray]:
    """station_id -> planned ``world_from_rig`` (4, 4) of a STATIONS table."""
    rows = stations.to_dict(orient="records")
    return {int(r["station_id"]): planned_pose({str(k): v for k, v in r.items()}) for r in rows}


@dataclass(frozen=True)
class Design:
    """The designed ``params`` (the given ones plus ``design_moves``) and ``views`` (the plate
    campaign with its added views); its Monte Carlo
    ``flatness_u_mm`` and ``campaign_s``; ``log``: one row per round (move, predicted u,
    campaign seconds, whether u is the prediction's own dense-form figure); ``seconds`` spent
    designing."""

    params: PlanParams
    views: ViewParams
    flatness_u_mm: float
    campaign_s: float
    log: list[dict[str, object]]
    seconds: float


def design_plan(
    scene: Scene,
    rig: Rig,
    params: PlanParams,
    views: ViewParams,
    plate: PlateParams,
    kin: CampaignKinematics,
    predict_params: PredictionParams,
    progress: Callable[[str], None] | None = None,
    moves: Sequence[str] = MOVES,
) -> Design:
    """Greedy design to ``params.target_flatness_u_mm`` within ``params.max_campaign_s``.

    Raises:
        InputError: a target <= 0, or one that cannot be met: the line gives the best
            reachable uncertainty and its campaign time.
    """
    t0 = time.perf_counter()
    target = params.target_flatness_u_mm
    if target is None or not target > 0:
        raise InputError(f"plan.target_flatness_u_mm must be a positive number of mm, got {target}")
    self_cal = predict_params.calibration_mode == "self"
    if self_cal:  # no plate campaign to extend, none to time
        moves = [m for m in moves if m != "plate_views"]
    cal_cache: dict[int, np.ndarray] = {}

    def cal(v: ViewParams) -> np.ndarray | None:
        if self_cal:
            return None
        if v.n_views not in cal_cache:
            sigma_px = plate_dot_sigma_px(rig, plate, v, predict_params)
            cal_cache[v.n_views] = expected_calibration_covariance(rig, plate, v, sigma_px)
        return cal_cache[v.n_views]

    def evaluate(p: PlanParams, v: ViewParams) -> tuple[float, float, dict[int, np.ndarray]]:
        """The ranking's u (fast covariance form), the campaign seconds and the poses."""
        plan = plan_stations(scene, rig, p)
        poses = poses_of(plan.stations)
        pc = panel_covariance(
            scene,
            rig,
            poses,
            predict_params.sigma,
            cal(v),
            fast=True,
            self_calibrating=self_cal,
            free_distortion=predict_params.free_distortion,
        )
        views_s = 0 if self_cal else v.n_views
        secs = campaign_time(plan.stations, kin, views_s).total_s
        return monte_carlo_u_mm(pc, predict_params), secs, poses

    def monte_carlo(v: ViewParams, poses: dict[int, np.ndarray]) -> float:
        """The prediction's own u (`predict`: the dense form), what the plan stage reports."""
        return predict(
            scene, rig, poses, predict_params, plate, v, calibration_cov=cal(v)
        ).flatness_u_mm

    cur = params.model_copy(update={"design_moves": ()})
    cur_views = views
    plan0 = plan_stations(scene, rig, cur)
    poses = poses_of(plan0.stations)
    secs = campaign_time(plan0.stations, kin, 0 if self_cal else cur_views.n_views).total_s
    if secs > params.max_campaign_s:
        raise InputError(
            f"the paper's plan already takes {secs:.0f} s, over plan.max_campaign_s "
            f"{params.max_campaign_s:.0f} s"
        )
    u = monte_carlo(cur_views, poses)
    log: list[dict[str, object]] = [dict(move="start", u_mm=u, campaign_s=secs, monte_carlo=True)]
    applied: list[str] = []
    stale = dict.fromkeys(moves, np.inf)  # last known gain per move (lazy greedy)
    while u > target:
        best = None
        fresh: set[str] = set()
        while True:
            live = sorted((m for m in stale if m not in fresh), key=lambda m: -stale[m])
            if not live or (best is not None and best[0] >= stale[live[0]]):
                break
            move = live[0]
            fresh.add(move)
            step = apply_move(scene, rig, cur, cur_views, move)
            try:
                if step is None:
                    raise InputError("beyond the limits")
                u_new, s_new, poses_new = evaluate(*step)
            except InputError:  # beyond a limit, or views that see too little
                del stale[move]
                continue
            if s_new > params.max_campaign_s or u_new >= u:
                del stale[move]
                continue
            gain = (u - u_new) / max(s_new - secs, 1e-3)
            stale[move] = gain
            if best is None or gain > best[0]:
                best = (gain, move, step, u_new, s_new, poses_new)
        if best is None:
            if not log[-1]["monte_carlo"]:
                u = monte_carlo(cur_views, poses)
            raise InputError(
                f"target flatness u {target:.4f} mm cannot be reached within the platform's limits "
                f"and plan.max_campaign_s {params.max_campaign_s:.0f} s: best reachable u "
                f"{u:.4f} mm in {secs:.0f} s of campaign"
            )
        _, move, (cur, cur_views), u, secs, poses = best
        applied.append(move)
        # The ranking's u is the dense form's to round-off; the stop is on the dense one, so
        # that the plan stage, replaying the design, reports the very figure the design met.
        checked = u <= target
        if checked:
            u = monte_carlo(cur_views, poses)
        log.append(dict(move=move, u_mm=u, campaign_s=secs, monte_carlo=checked))
        if progress is not None:
            progress(f"design: + {move}: u ~ {u:.4f} mm, campaign {secs:.0f} s")
    return Design(
        params=params.model_copy(update={"design_moves": tuple(applied)}),
        views=cur_views,
        flatness_u_mm=u,
        campaign_s=secs,
        log=log,
        seconds=time.perf_counter() - t0,
    )
