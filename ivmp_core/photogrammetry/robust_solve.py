"""The robust solves of the bundle adjustment: pycolmap's rig bundle adjuster with a robust loss,
one fixed frame as the gauge, and rejection rounds of the worst residuals per target.

`solve_rejecting` is the first step of `bundle_adjustment.adjust`: it builds the model from the
reconstruction, solves, rejects the observations whose residual exceeds ``reject_k`` robust
sigma0 (the worst per target per round, each with its reason), and repeats until none is (or
`max_reject_fraction` of the observations is reached: one more solve without them, then stop).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import pycolmap

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.colmap_model import (
    ColmapModel,
    apply_network,
    build_model,
    read_points,
    read_poses,
    to_network,
)
from ivmp_core.photogrammetry.colmap_rig import CAMERA_IDS, rig_from_colmap
from ivmp_core.photogrammetry.image_intrinsics import centre_image_offsets
from ivmp_core.photogrammetry.network import (
    DISTORTION_NAMES,
    Network,
    residuals_px,
    weighted_refinement,
    whitened,
)

# Median of a 2-D standard normal vector's length (Rayleigh): sqrt(2 ln 2).
_RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
_LOSSES = {
    "huber": pycolmap.LossFunctionType.HUBER,
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
    "trivial": pycolmap.LossFunctionType.TRIVIAL,
}


def free_intrinsics(p: AdjustParams) -> tuple[str, ...]:
    """The intrinsics the adjustment refines (self-calibration), in `INTRINSIC_NAMES` order."""
    names: list[str] = []
    if p.refine_focal_length:
        names += ["fx", "fy"]
    if p.refine_principal_point:
        names += ["cx", "cy"]
    if p.refine_distortion:
        names += list(DISTORTION_NAMES)
    return tuple(names)


def _solve(model: ColmapModel, params: AdjustParams, fixed_frame: int, loss_px: float) -> None:
    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_sensor_from_rig = params.refine_sensor_from_rig
    opt.refine_focal_length = params.refine_focal_length
    opt.refine_principal_point = params.refine_principal_point
    # COLMAP refines a camera's extra parameters as one group, and FULL_OPENCV's rational
    # k4..k6 are not in our model: distortion is self-calibrated in the weighted steps instead.
    opt.refine_extra_params = False
    opt.print_summary = False
    opt.min_track_length = params.min_rays
    opt.ceres.loss_function_type = _LOSSES[params.loss]
    opt.ceres.loss_function_scale = loss_px
    so = opt.ceres.solver_options
    so.max_num_iterations = params.max_solver_iterations
    # Residuals are ~0.01 px: Ceres's default absolute gradient tolerance (1e-4) stops early.
    so.gradient_tolerance = 1e-12
    so.function_tolerance = 1e-12
    so.parameter_tolerance = 1e-12
    so.num_threads = 1  # deterministic, and the network is small
    cfg = pycolmap.BundleAdjustmentConfig()
    rec = model.reconstruction
    for image_id in rec.reg_image_ids():
        cfg.add_image(image_id)
    if not (params.refine_focal_length or params.refine_principal_point):
        for cid in CAMERA_IDS.values():
            cfg.set_constant_cam_intrinsics(cid)
    cfg.set_constant_rig_from_world_pose(fixed_frame)
    summary = pycolmap.create_default_bundle_adjuster(opt, cfg, rec).solve()
    if not summary.is_solution_usable():
        raise InputError(f"bundle adjustment failed: {summary.termination_type}")


def model_rig(model: ColmapModel, rig: Rig, params: AdjustParams) -> Rig:
    """The rig as the model now has it; the calibration itself (bit for bit) when nothing of
    it was refined."""
    if not (free_intrinsics(params) or params.refine_sensor_from_rig):
        return rig
    rec = model.reconstruction
    return rig_from_colmap({c: rec.camera(i) for c, i in CAMERA_IDS.items()}, rec.rig(1), rig)


# A self-calibrated camera whose principal distance left this factor of its start, or whose
# principal point left the image, has run into a degenerate solution (a near-planar network
# trades the focal length against the depth): the run stops with one line instead of carrying
# it on (rendered quick demo, seed 111 from the nominal start: fx 1091 -> 471 px in one solve).
_FOCAL_FACTOR_LIMIT = 1.5


def check_intrinsics(model: ColmapModel, start: Rig) -> None:
    """Raise InputError naming the camera when its adjusted intrinsics are not physical:
    non-finite, the principal distance beyond _FOCAL_FACTOR_LIMIT of its start, or the
    principal point outside the image."""
    rec = model.reconstruction
    for name, cid in CAMERA_IDS.items():
        cam = rec.camera(cid)
        fx, fy, cx, cy = (float(v) for v in cam.params[:4])
        ref = start.intrinsics(name)
        bad = None
        if not np.isfinite(cam.params).all():
            bad = "non-finite parameters"
        elif not (1 / _FOCAL_FACTOR_LIMIT < fx / ref.fx_px < _FOCAL_FACTOR_LIMIT) or not (
            1 / _FOCAL_FACTOR_LIMIT < fy / ref.fy_px < _FOCAL_FACTOR_LIMIT
        ):
            bad = f"focal length {fx:.0f} / {fy:.0f} px from a start of {ref.fx_px:.0f} px"
        elif not (0.0 <= cx <= ref.width_px and 0.0 <= cy <= ref.height_px):
            bad = f"principal point ({cx:.0f}, {cy:.0f}) px outside the image"
        if bad:
            raise InputError(
                f"self-calibration diverged: {name} camera {bad}; the network does not "
                "determine its intrinsics from this start (give calibrate.focal_length_mm and "
                "the sensor size, fix adjust.refine_principal_point, or calibrate the rig)"
            )


def _fixed_frame(model: ColmapModel, params: AdjustParams) -> tuple[int, int]:
    counts = model.obs["station_id"].value_counts(sort=False).sort_index()
    station = params.fixed_station
    if station is None:
        station = int(counts.index[int(np.argmax(counts.to_numpy()))])
    elif station not in model.frame_of_station:
        raise InputError(f"fixed_station {station} is not a registered, observed station")
    return int(station), model.frame_of_station[int(station)]


def _reject(
    net: Network, obs: pd.DataFrame, k: float, round_no: int
) -> tuple[list[dict[str, Any]], float]:
    """The worst observation per target whose residual exceeds ``k`` robust sigma0."""
    w = np.linalg.norm(whitened(net, residuals_px(net)), axis=1) / net.sigma
    s0 = float(np.median(w)) / _RAYLEIGH_MEDIAN if len(w) else 0.0
    if not s0 > 1e-12:
        # Residuals all ~0: an exactly determined network, where no residual can tell an
        # outlier (and w / s0 would divide by zero).
        return [], s0
    bad = np.flatnonzero(w > k * s0)
    out: list[dict[str, Any]] = []
    seen: set[int] = set()
    for i in bad[np.argsort(-w[bad])]:
        if int(net.point[i]) in seen:
            continue
        seen.add(int(net.point[i]))
        row = obs.iloc[i]
        res = float(w[i] * net.sigma[i])
        out.append(
            {
                "obs_index": int(row["obs_index"]),
                "iteration": round_no,
                "reason": (
                    f"residual {res:.4f} px = {w[i] / s0:.1f} x sigma_px {net.sigma[i]:.4f} "
                    f"x robust sigma0 {s0:.2f} > {k:g} (round {round_no})"
                ),
            }
        )
    return out, s0


def _fit_distortion(
    model: ColmapModel, rig: Rig, params: AdjustParams, free: tuple[str, ...], station: int
) -> Network:
    """Self-calibration: fit the distortion (pycolmap holds it) and the per-image intrinsics
    before residuals are judged; returns the fitted network (its per-image offsets are in it
    only: COLMAP has one camera per sensor).

    Started without a calibration, the distortion is zero, and a real lens's displaces the
    image corners by many pixels: judged so, rejection would shed the correct observations
    at the image edges (10 % of them on the quick demo) instead of the outliers."""
    cur = model_rig(model, rig, params)
    net, targets, stations = to_network(
        model,
        cur,
        (free, free),
        params.refine_sensor_from_rig,
        params.anisotropic_weights,
        params.per_image_intrinsics,
    )
    weighted_refinement(net, np.arange(len(net.uv)), stations.index(station), 20)
    centre_image_offsets(net)
    apply_network(model, net, targets, stations)
    return net


@dataclass
class Rounds:
    """The robust solves with rejection (`solve_rejecting`): the last model and what it left."""

    model: ColmapModel
    rig: Rig  # the model's rig after the last solve
    excluded: dict[int, dict[str, Any]]  # obs_index -> its rejection record
    rounds: int
    bounded: str | None  # why rejection stopped early
    fixed_station: int
    img_station: dict[str, int]


def solve_rejecting(
    observations: pd.DataFrame,
    images: pd.DataFrame,
    rig: Rig,
    poses: pd.DataFrame,
    tracks: pd.DataFrame,
    points: pd.DataFrame,
    params: AdjustParams,
    free: tuple[str, ...],
) -> Rounds:
    """pycolmap's robust solves, rejecting the worst residuals per round until none is left
    (or the rejection bound is reached: one more solve without them, then stop)."""
    excluded: dict[int, dict[str, Any]] = {}
    cur_rig, cur_poses, cur_points = rig, poses, points
    model: ColmapModel | None = None
    rounds = 0
    n_rejected = 0  # rejections by residual (not targets lost for too few rays)
    bounded: str | None = None  # why rejection stopped early
    img_station = dict(zip(images["image_id"], images["station_id"].astype(int), strict=True))
    loss_px = params.loss_scale_sigmas * float(np.median(observations["sigma_px"]))
    for round_no in range(1, params.max_rejection_rounds + 2):
        rounds = round_no
        live = tracks[~tracks["obs_index"].isin(list(excluded))]
        model = build_model(
            cur_rig, images, cur_poses, live, cur_points, observations, params.min_rays
        )
        # Matched observations of registered stations that did not make it into the model
        # belong to targets with too few rays: logged, not silently dropped.
        live_idx = live["obs_index"].to_numpy(dtype=np.int64)
        live_station = observations["image_id"].iloc[live_idx].map(img_station).to_numpy()
        lost = ~np.isin(live_idx, model.obs["obs_index"].to_numpy()) & np.isin(
            live_station, list(model.frame_of_station)
        )
        for oi in live_idx[lost]:
            excluded[int(oi)] = {
                "obs_index": int(oi),
                "iteration": round_no,
                "reason": f"target seen in fewer than {params.min_rays} registered images",
            }
        fixed_station, fixed_frame = _fixed_frame(model, params)
        # Round 1 holds the principal point: freed together with the focal length from a
        # nominal start, a near-planar network can fall into a degenerate solution (rendered
        # self demo seed 111: fx 1091 -> 472 px); from round 1's focal length and distortion
        # the later rounds free it.
        step_params, step_free = params, free
        staged = (
            round_no == 1
            and params.refine_principal_point
            and params.max_rejection_rounds > 0
            and not {"cx", "cy"} & set(params.per_image_intrinsics)
        )
        if staged:
            step_params = params.model_copy(update={"refine_principal_point": False})
            step_free = tuple(n for n in free if n not in ("cx", "cy"))
        _solve(model, step_params, fixed_frame, loss_px)
        if free:
            check_intrinsics(model, rig)
        fitted = None
        if params.refine_distortion or params.per_image_intrinsics:
            fitted = _fit_distortion(model, rig, step_params, step_free, fixed_station)
            check_intrinsics(model, rig)
        cur_rig = model_rig(model, rig, params)
        if params.per_image_intrinsics and fitted is not None:
            net = fitted  # judged with its images' own intrinsics
        else:
            net, _, _ = to_network(
                model,
                cur_rig,
                (free, free),
                params.refine_sensor_from_rig,
                params.anisotropic_weights,
            )
        if round_no > params.max_rejection_rounds or bounded is not None:
            break
        new, _ = _reject(net, model.obs, params.reject_k, round_no)
        allowance = int(params.max_reject_fraction * len(tracks)) - n_rejected
        if len(new) > allowance:  # `new` is worst first; one more solve without them, then stop
            new = new[: max(allowance, 0)]
            bounded = (
                f"stopped in round {round_no} at {n_rejected + len(new)} rejections "
                f"(max_reject_fraction {params.max_reject_fraction:g} of {len(tracks)} "
                f"observations; reject_k {params.reject_k:g})"
            )
        if not new and not staged:
            break
        n_rejected += len(new)
        excluded.update({r["obs_index"]: r for r in new})
        cur_points = read_points(model)
        cur_poses = read_poses(model)
    assert model is not None
    return Rounds(model, cur_rig, excluded, rounds, bounded, fixed_station, img_station)
