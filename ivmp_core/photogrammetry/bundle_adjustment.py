"""Rig-constrained bundle adjustment (paper section 3.2, Eqs. 3-7) with scale bars and sigmas.

Unknowns are the main camera's pose per station (pycolmap ``Frame.rig_from_world``) and the
targets; the assistant's pose is the main pose composed with the calibrated
``assistant_from_main`` (``refine_sensor_from_rig`` off, pycolmap's default is on). The gauge is
ONE fixed frame (the station with most observations): a calibrated baseline already fixes
scale, and pycolmap's two-cameras gauge would remove a seventh, real degree of freedom.

Steps: pycolmap solves with a robust loss (scale = a few sigma_px); observations whose
residual exceeds ``reject_k`` robust sigma0 are rejected (the worst per target per round, each
with its reason) and the adjustment repeats until none is; a few Gauss-Newton steps then weigh
each observation by its own sigma_px (pycolmap cannot) and self-calibrate distortion (k1, k2,
p1, p2, k3: COLMAP would free FULL_OPENCV's rational terms too). With the rig refined, scale comes from
the bars' certificates (a similarity about the origin); without, the bars only check it. The
result is moved into the antenna datum (`datum`), and the full marginal covariance of the panel
points comes from `covariance` in the free-network datum, scaled by sigma0^2.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd
import pycolmap
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.params import Params
from ivmp_core.photogrammetry.adjust_tables import (
    check_rig_fits_images,
    qa_table,
    rejected_table,
    residual_table,
)
from ivmp_core.photogrammetry.colmap_model import (
    ColmapModel,
    apply_network,
    build_model,
    read_points,
    read_poses,
    to_network,
)
from ivmp_core.photogrammetry.colmap_rig import CAMERA_IDS, rig_from_colmap
from ivmp_core.photogrammetry.covariance import network_sigma0
from ivmp_core.photogrammetry.datum import DATUM_DESCRIPTION, antenna_from_world
from ivmp_core.photogrammetry.eccentricity import Eccentricity, network_eccentricity
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from ivmp_core.photogrammetry.network import (
    Network,
    residuals_px,
    weighted_refinement,
    whitened,
)
from ivmp_core.photogrammetry.scale_bars import (
    ScaleBarGateParams,
    ScaleBarSpec,
    bar_scale_factor,
    bar_target_ids,
    check_bar_specs,
    evaluate_bars,
    scale_kind,
)
from ivmp_core.photogrammetry.sparse_covariance import (
    add_bar_scale_uncertainty_factored,
    sparse_network_covariance,
)

# Median of a 2-D standard normal vector's length (Rayleigh): sqrt(2 ln 2).
_RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
_LOSSES = {
    "huber": pycolmap.LossFunctionType.HUBER,
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
    "trivial": pycolmap.LossFunctionType.TRIVIAL,
}


class AdjustParams(Params):
    """``[adjust]`` parameters. Defaults: the paper's rig-constrained, calibrated adjustment."""

    refine_sensor_from_rig: bool = False  # True: baseline free, scale from the bars
    refine_focal_length: bool = False  # self-calibration per camera: fx, fy
    refine_principal_point: bool = False  # cx, cy
    refine_distortion: bool = False  # k1, k2, p1, p2, k3 (in the weighted steps, see below)
    loss: Literal["huber", "cauchy", "soft_l1", "trivial"] = "huber"
    loss_scale_sigmas: float = Field(default=3.0, gt=0.0, le=1000.0, allow_inf_nan=False)
    reject_k: float = Field(default=5.0, ge=2.0, le=100.0, allow_inf_nan=False)
    max_rejection_rounds: int = Field(default=10, ge=0, le=100)
    # Never reject more than this fraction of the observations in all (the worst first): a
    # small reject_k would otherwise shed ~13 % of good observations per round (the Rayleigh
    # tail beyond 2 sigma) until nothing determines the network. The QA gate
    # max_rejected_fraction (2 %) still fails a run that rejects this much.
    max_reject_fraction: float = Field(default=0.1, gt=0.0, le=0.5, allow_inf_nan=False)
    max_solver_iterations: int = Field(default=100, ge=1, le=10000)
    weighted_steps: int = Field(default=3, ge=0, le=20)
    fixed_station: int | None = Field(default=None, ge=0)
    min_rays: int = Field(default=2, ge=2, le=100)
    compute_covariance: bool = True
    eccentricity_passes: int = Field(default=2, ge=0, le=10)
    """Correct the image points for perspective eccentricity (`eccentricity`) and step the
    weighted adjustment again, this many times; 0 = adjust the ellipse centres as measured."""
    eccentricity_neighbours: int = Field(default=8, ge=3, le=100)
    propagate_calibration: bool = True
    # Weight each observation by extraction's full 2x2 centre covariance (an oblique target's
    # ellipse is centred worse along its major axis); False: by sigma_px alone.
    anisotropic_weights: bool = True
    """Add the calibration's covariance (when it has one) to the points' covariance."""
    # QA gates
    sigma0_min: float = Field(default=0.5, gt=0.0, le=100.0, allow_inf_nan=False)
    sigma0_max: float = Field(default=2.0, gt=0.0, le=100.0, allow_inf_nan=False)
    max_rms_px: float = Field(default=0.5, gt=0.0, le=100.0, allow_inf_nan=False)
    max_rejected_fraction: float = Field(default=0.02, ge=0.0, le=1.0, allow_inf_nan=False)
    min_rays_gate: int = Field(default=3, ge=2, le=100)
    bar_gate: ScaleBarGateParams = ScaleBarGateParams()


@dataclass(frozen=True)
class AdjustResult:
    """Adjusted network; tables as agreed (COMMON.md / contract 3), all in the antenna datum.

    ``points3d``: target_id str, x_mm, y_mm, z_mm, sx_mm, sy_mm, sz_mm float64, n_obs int64,
    coded bool (panel targets only). ``covariance``: the points' covariance in points3d row
    order as factors (`factored_covariance`; None without `compute_covariance`);
    ``covariance_mm2`` builds the dense (3N, 3N) from it, only when asked.
    ``scale_bars``: bar_id, target_id_a, target_id_b, length_mm, certified_length_mm,
    residual_mm, limit_mm, passed, detail. ``residuals``: obs_index, image_id, target_id, du_px,
    dv_px, residual_px, sigma_px, used. ``rejected``: obs_index, image_id, target_id, u_px,
    v_px, residual_px, sigma_px, iteration, reason. ``poses``: station_id, qw..tz_mm
    (rig_from_world, antenna datum). ``qa``: gate, value, limit, unit, passed, detail.
    """

    points3d: pd.DataFrame
    covariance: FactoredCovariance | None
    scale_bars: pd.DataFrame
    residuals: pd.DataFrame
    rejected: pd.DataFrame
    poses: pd.DataFrame
    qa: pd.DataFrame
    summary: dict[str, Any]
    rig: Rig
    model: pycolmap.Reconstruction

    @property
    def covariance_mm2(self) -> np.ndarray:
        """Dense (3N, 3N) covariance, mm^2 (NaN without one): O(N^2), small networks only."""
        if self.covariance is None:
            return np.full((3 * len(self.points3d),) * 2, np.nan)
        return self.covariance.dense()


def _free_intrinsics(p: AdjustParams) -> tuple[str, ...]:
    names: list[str] = []
    if p.refine_focal_length:
        names += ["fx", "fy"]
    if p.refine_principal_point:
        names += ["cx", "cy"]
    if p.refine_distortion:
        names += ["k1", "k2", "p1", "p2", "k3"]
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


def _model_rig(model: ColmapModel, rig: Rig, params: AdjustParams) -> Rig:
    """The rig as the model now has it; the calibration itself (bit for bit) when nothing of
    it was refined."""
    if not (_free_intrinsics(params) or params.refine_sensor_from_rig):
        return rig
    rec = model.reconstruction
    return rig_from_colmap({c: rec.camera(i) for c, i in CAMERA_IDS.items()}, rec.rig(1), rig)


def _images_seeing(
    tracks: pd.DataFrame,
    observations: pd.DataFrame,
    excluded: dict[int, dict[str, Any]],
    img_station: dict[str, int],
    stations: set[int],
) -> dict[str, int]:
    """Registered images in which each target was matched and not rejected for its residual
    (a lone observation that could not be triangulated still counts: "seen in 1 image")."""
    bad = [i for i, e in excluded.items() if not str(e["reason"]).startswith("target seen in")]
    t = tracks[~tracks["obs_index"].isin(bad)]
    st = observations["image_id"].iloc[t["obs_index"].to_numpy()].map(img_station).to_numpy()
    t = t[np.isin(st, list(stations))]
    return {str(k): int(v) for k, v in t["target_id"].astype(str).value_counts().items()}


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


def _eccentricity_summary(ecc: Eccentricity | None, passes: int) -> dict[str, Any]:
    if ecc is None:
        return {"applied": False, "passes": passes}
    length = np.linalg.norm(ecc.bias_px, axis=1)
    return {
        "applied": True,
        "passes": passes,
        "n_targets_corrected": int(ecc.corrected.sum()),
        "n_targets_not_planar": int((~ecc.corrected).sum()),
        "bias_px_median": float(np.median(length)),
        "bias_px_max": float(length.max(initial=0.0)),
        "target_diameter_mm_median": float(np.nanmedian(2.0 * ecc.radius_mm))
        if ecc.corrected.any()
        else None,
    }


def adjust(
    observations: pd.DataFrame,
    images: pd.DataFrame,
    rig: Rig,
    poses: pd.DataFrame,
    tracks: pd.DataFrame,
    points: pd.DataFrame,
    bars: Sequence[ScaleBarSpec],
    params: AdjustParams,
    rig_covariance: np.ndarray | None = None,
) -> AdjustResult:
    """Adjust the reconstruction; see the module docstring and `AdjustResult`.

    Args:
        observations: the OBSERVATIONS table (row position = obs_index).
        images: image_id, station_id, camera (and width_px, height_px when known: checked
            against the calibration).
        rig: the calibration (never the simulator's truth).
        poses, tracks, points: RECON's tables (`reconstruction.InitialReconstruction`).
        bars: scale-bar certificates; their end targets are excluded from points3d.
        rig_covariance: (24, 24) covariance of the calibration (`rig_quality`'s order), added
            to the points' covariance (`covariance`); None: the calibration counts as exact.
    """
    t0 = time.perf_counter()
    check_bar_specs(bars)
    check_rig_fits_images(rig, images)
    if params.sigma0_min >= params.sigma0_max:
        raise InputError("adjust: sigma0_min must be below sigma0_max")
    if len(tracks) < 6:
        raise InputError(f"only {len(tracks)} matched observations; an adjustment needs more")
    free = _free_intrinsics(params)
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
        _solve(model, params, fixed_frame, loss_px)
        cur_rig = _model_rig(model, rig, params)
        net, _, _ = to_network(
            model, cur_rig, (free, free), params.refine_sensor_from_rig, params.anisotropic_weights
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
        if not new:
            break
        n_rejected += len(new)
        excluded.update({r["obs_index"]: r for r in new})
        cur_points = read_points(model)
        cur_poses = read_poses(model)
    assert model is not None
    net, targets, stations = to_network(
        model, cur_rig, (free, free), params.refine_sensor_from_rig, params.anisotropic_weights
    )
    used = np.arange(len(net.uv))
    fixed_index = stations.index(fixed_station)
    # Distortion is only refined here, from pycolmap's optimum: allow steps to convergence.
    n_steps = max(params.weighted_steps, 20) if params.refine_distortion else params.weighted_steps
    steps = weighted_refinement(net, used, fixed_index, n_steps)
    measured_uv = net.uv.copy()
    semi_major = observations["semi_major_px"].to_numpy(dtype=float)[model.obs["obs_index"]]
    ecc = None
    for _ in range(params.eccentricity_passes):
        ecc = network_eccentricity(net, semi_major, params.eccentricity_neighbours)
        net.uv = measured_uv - ecc.bias_px
        steps += weighted_refinement(net, used, fixed_index, max(n_steps, 3))

    bar_ids = bar_target_ids(bars)
    end_ids = {t for b in bars for t in (b.target_id_a, b.target_id_b)}  # bars and distances
    scaled = False
    n_img = {str(k): int(v) for k, v in model.obs["target_id"].value_counts().items()}
    scale, scale_u, scale_note = 1.0, 0.0, "calibrated baseline"
    point_of = {t: i for i, t in enumerate(targets)}
    if params.refine_sensor_from_rig:
        ends = {t: net.X[point_of[t]] for t in end_ids if t in point_of and n_img.get(t, 0) >= 2}
        try:
            scale, scale_u = bar_scale_factor(bars, ends)
            scale_note = "scale bars (rig relative pose refined)"
            scaled = True
        except InputError:
            scale_note = "NONE: no bar measured; baseline refined, scale undetermined"
        net.X *= scale
        net.t *= scale
        net.assistant_from_main[:3, 3] *= scale
    panel = np.array([i for i, t in enumerate(targets) if t not in bar_ids], dtype=int)
    if len(panel) < 3:
        raise InputError(f"only {len(panel)} panel targets were adjusted; need >= 3")
    centres = -np.einsum("fji,fj->fi", net.R, net.t)
    a_from_w = antenna_from_world(net.X[panel], centres, net.R[:, 0, :])
    ra, ta = a_from_w[:3, :3], a_from_w[:3, 3]
    net.X = net.X @ ra.T + ta
    net.t = net.t - np.einsum("fij,j->fi", net.R @ ra.T, ta)
    net.R = net.R @ ra.T
    apply_network(model, net, targets, stations)

    cov_panel: FactoredCovariance | None = None
    sigma0, calibration_share = float("nan"), float("nan")
    redundancy: int | None = None
    if not params.compute_covariance:  # sigma0 still gates the run; no uncertainty follows
        sigma0, redundancy = network_sigma0(net, used, params.refine_sensor_from_rig)
    else:
        cal_cov = rig_covariance if params.propagate_calibration else None
        cov = sparse_network_covariance(net, used, panel, params.refine_sensor_from_rig, cal_cov)
        sigma0, calibration_share = cov.sigma0, cov.calibration_share
        redundancy = cov.redundancy
        bar_rows = [
            (
                point_of[b.target_id_a],
                point_of[b.target_id_b],
                b.certified_length_mm,
                b.certificate_u_mm,
            )
            for b in bars
            if b.target_id_a in point_of and b.target_id_b in point_of
        ]
        if params.refine_sensor_from_rig and bar_rows:
            cov_panel = add_bar_scale_uncertainty_factored(cov.points, net.X, panel, bar_rows)
        else:
            cov_panel = cov.points.selected(panel)
    final_rig = _model_rig(model, rig, params)
    sig = np.full((len(panel), 3), np.nan) if cov_panel is None else cov_panel.sigmas()
    coded_of = (
        dict(zip(points["target_id"].astype(str), points["coded"].astype(bool), strict=True))
        if "coded" in points
        else {}
    )
    order = [
        str(t)
        for t in points["target_id"].astype(str)
        if str(t) in point_of and str(t) not in bar_ids
    ]
    pos_in_panel = {targets[i]: k for k, i in enumerate(panel)}
    perm = np.array([pos_in_panel[t] for t in order], dtype=int)
    xyz = net.X[[point_of[t] for t in order]]
    points3d = pd.DataFrame(
        {
            "target_id": order,
            "x_mm": xyz[:, 0],
            "y_mm": xyz[:, 1],
            "z_mm": xyz[:, 2],
            "sx_mm": sig[perm, 0],
            "sy_mm": sig[perm, 1],
            "sz_mm": sig[perm, 2],
            "n_obs": np.array([n_img[t] for t in order], dtype=np.int64),
            "coded": [bool(coded_of.get(t, t.isdigit())) for t in order],
        }
    )
    ends_mm = {t: net.X[point_of[t]] for t in end_ids if t in point_of}
    seen = _images_seeing(tracks, observations, excluded, img_station, set(stations))
    bars_df = evaluate_bars(bars, ends_mm, params.bar_gate, seen)
    residuals = residual_table(
        net,
        model.obs,
        observations,
        tracks,
        excluded,
        targets,
        stations,
        images,
        None if ecc is None else ecc.bias_px,
    )
    rejected = rejected_table(observations, excluded, residuals)
    seconds = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "sigma0": sigma0,
        "redundancy": redundancy,
        "covariance": "computed"
        if params.compute_covariance
        else "not computed (adjust.compute_covariance = false): no uncertainty",
        "iterations": rounds,
        "weighted_steps": steps,
        "n_observations": int(len(used)),
        "n_rejected": int(len(rejected)),
        "n_points": int(len(targets)),
        "n_panel_points": int(len(points3d)),
        "fixed_station": fixed_station,
        "scale_source": scale_note,
        "scale": scale_kind(bars, params.refine_sensor_from_rig, scaled),
        "scale_factor": scale,
        "scale_factor_u": scale_u,
        "datum": DATUM_DESCRIPTION,
        "antenna_from_adjustment": a_from_w.tolist(),
        "rig_used": "self-calibrated" if free else "calibrated",
        "refine_sensor_from_rig": params.refine_sensor_from_rig,
        "eccentricity": _eccentricity_summary(ecc, params.eccentricity_passes),
        "rejection_bounded": bounded,
        "calibration_uncertainty": (
            "adjusted: the refined intrinsics"
            + (" and relative pose" if params.refine_sensor_from_rig else "")
            + " are unknowns of the adjustment and of its covariance"
            if free and rig_covariance is None
            else "propagated"
            if rig_covariance is not None and params.propagate_calibration
            else "absent: not propagated (the rig calibration carries no covariance)"
            if rig_covariance is None
            else "not propagated (adjust.propagate_calibration = false)"
        ),
        "calibration_share_of_variance": calibration_share,
        "seconds": seconds,
    }
    qa = qa_table(params, summary, net, residuals, bars_df, points3d, poses, points, rig, final_rig)
    return AdjustResult(
        points3d=points3d,
        covariance=None if cov_panel is None else cov_panel.selected(perm),
        scale_bars=bars_df,
        residuals=residuals,
        rejected=rejected,
        poses=read_poses(model),
        qa=qa,
        summary=summary,
        rig=final_rig,
        model=model.reconstruction,
    )
