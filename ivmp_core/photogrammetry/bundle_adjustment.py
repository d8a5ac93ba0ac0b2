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
the bars' certificates (a similarity about the origin); self-calibrating, the bars are also
distance observations of the weighted steps and of the covariance; without, the bars only
check it. The
result is moved into the antenna datum (`datum`), and the full marginal covariance of the panel
points comes from `covariance` in the free-network datum, scaled by sigma0^2.

`adjust` runs these as named steps: `robust_solve.solve_rejecting` (the pycolmap solves and the
rejection rounds), `_refine` (weighted steps, eccentricity), `_scale_by_bars`,
`_to_antenna_datum`, `_panel_covariance`, `_points_table`. (About 470 lines: the steps share
the adjustment's intermediate network and are read in order here; the robust solves, the
tables and the parameters are already their own modules.)
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import pycolmap

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.adjust_tables import (
    check_rig_fits_images,
    qa_table,
    rejected_table,
    residual_table,
)
from ivmp_core.photogrammetry.colmap_model import (
    apply_network,
    read_poses,
    to_network,
)
from ivmp_core.photogrammetry.covariance import network_sigma0
from ivmp_core.photogrammetry.datum import DATUM_DESCRIPTION, antenna_from_world
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from ivmp_core.photogrammetry.image_intrinsics import (
    centre_image_offsets,
    check_image_terms,
    image_offset_summary,
)
from ivmp_core.photogrammetry.network import (
    Network,
    weighted_refinement,
)
from ivmp_core.photogrammetry.network_eccentricity import Eccentricity, network_eccentricity
from ivmp_core.photogrammetry.robust_solve import (
    Rounds,
    free_intrinsics,
    model_rig,
    solve_rejecting,
)
from ivmp_core.photogrammetry.scale_bars import (
    ScaleBarSpec,
    bar_distances,
    bar_scale_factor,
    bar_target_ids,
    check_bar_specs,
    evaluate_bars,
    scale_kind,
)
from ivmp_core.photogrammetry.sparse_covariance import (
    add_bar_scale_uncertainty_factored,
    condition_on_distances,
    sparse_network_covariance,
)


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


@dataclass
class _Refined:
    """The network after the weighted steps and the eccentricity passes (`_refine`)."""

    net: Network
    targets: list[str]
    stations: list[int]
    used: np.ndarray
    steps: int
    ecc: Eccentricity | None
    distances: np.ndarray | None  # self-calibration: the bars observed in the adjustment


@dataclass
class _Scale:
    scale: float
    scale_u: float
    note: str
    scaled: bool  # the bars set the scale (rig refined and a bar measured)


@dataclass
class _PanelCovariance:
    covariance: FactoredCovariance | None  # panel points, in panel order
    sigma0: float
    calibration_share: float
    redundancy: int | None
    # bar_id -> sigma of its measured length, mm (bars that are an independent check only).
    bar_sigma_mm: dict[int, float] = field(default_factory=dict)


def _check_inputs(
    bars: Sequence[ScaleBarSpec],
    rig: Rig,
    images: pd.DataFrame,
    tracks: pd.DataFrame,
    params: AdjustParams,
) -> None:
    check_bar_specs(bars)
    check_rig_fits_images(rig, images)
    check_image_terms(params)
    if params.sigma0_min >= params.sigma0_max:
        raise InputError("adjust: sigma0_min must be below sigma0_max")
    if len(tracks) < 6:
        raise InputError(f"only {len(tracks)} matched observations; an adjustment needs more")


def _refine(
    solved: Rounds,
    observations: pd.DataFrame,
    params: AdjustParams,
    free: tuple[str, ...],
    bars: Sequence[ScaleBarSpec],
) -> _Refined:
    """Gauss-Newton steps weighing each observation by its own sigma, then the eccentricity
    passes (the measured points corrected, stepped again). Self-calibrating with the relative
    pose refined, the bars are observations of these steps: on a flat panel seen obliquely a
    focal length error stretches the network along the viewing direction (x) against y, a
    mode the images hardly see and the bars (one along x, one along y) measure."""
    model = solved.model
    net, targets, stations = to_network(
        model,
        solved.rig,
        (free, free),
        params.refine_sensor_from_rig,
        params.anisotropic_weights,
        params.per_image_intrinsics,
    )
    distances = None
    if free and params.refine_sensor_from_rig:
        n_img = {str(k): int(v) for k, v in model.obs["target_id"].value_counts().items()}
        distances = bar_distances(bars, {t: i for i, t in enumerate(targets)}, n_img)
    used = np.arange(len(net.uv))
    fixed_index = stations.index(solved.fixed_station)
    # Distortion is only refined here, from pycolmap's optimum: allow steps to convergence.
    fitting = params.refine_distortion or params.per_image_intrinsics
    n_steps = max(params.weighted_steps, 20) if fitting else params.weighted_steps
    steps = weighted_refinement(net, used, fixed_index, n_steps, distances)
    measured_uv = net.uv.copy()
    rows = model.obs["obs_index"]
    semi_major = observations["semi_major_px"].to_numpy(dtype=float)[rows]
    semi_minor = observations["semi_minor_px"].to_numpy(dtype=float)[rows]
    edge_width = (
        observations["edge_width_px"].to_numpy(dtype=float)[rows]
        if "edge_width_px" in observations
        else None
    )
    ecc = None
    for _ in range(params.eccentricity_passes):
        ecc = network_eccentricity(
            net,
            semi_major,
            params.eccentricity_neighbours,
            semi_minor_px=semi_minor,
            edge_width_px=edge_width,
        )
        net.uv = measured_uv - ecc.bias_px
        steps += weighted_refinement(net, used, fixed_index, max(n_steps, 3), distances)
    centre_image_offsets(net)
    return _Refined(net, targets, stations, used, steps, ecc, distances)


def _scale_by_bars(
    net: Network,
    bars: Sequence[ScaleBarSpec],
    point_of: dict[str, int],
    n_img: dict[str, int],
    params: AdjustParams,
    rig_t_mm: np.ndarray,
) -> _Scale:
    """With the rig's relative pose refined, the bars' certificates set the scale (a similarity
    about the origin, applied to `net` in place); otherwise the calibrated baseline does. With
    neither, the refined baseline is set to `params.scale_free_baseline_mm` (else the input
    rig's `rig_t_mm` length): a stated unit instead of whatever the solver drifted to."""
    end_ids = {t for b in bars for t in (b.target_id_a, b.target_id_b)}  # bars and distances
    if not params.refine_sensor_from_rig:
        return _Scale(1.0, 0.0, "calibrated baseline", False)
    scale, scale_u, note, scaled = 1.0, 0.0, "calibrated baseline", False
    ends = {t: net.X[point_of[t]] for t in end_ids if t in point_of and n_img.get(t, 0) >= 2}
    try:
        scale, scale_u = bar_scale_factor(bars, ends)
        note = "scale bars (rig relative pose refined)"
        scaled = True
    except InputError:
        gauge = params.scale_free_baseline_mm or float(np.linalg.norm(rig_t_mm))
        refined = float(np.linalg.norm(net.assistant_from_main[:3, 3]))
        scale = gauge / refined if refined > 0.0 else 1.0
        note = (
            "NONE: no bar measured; baseline refined, scale undetermined (lengths in units that"
            f" make the rig baseline {gauge:g})"
        )
    net.X *= scale
    net.t *= scale
    net.assistant_from_main[:3, 3] *= scale
    return _Scale(scale, scale_u, note, scaled)


def _to_antenna_datum(net: Network, panel: np.ndarray) -> np.ndarray:
    """Move `net` (in place) into the antenna datum of its panel points; returns antenna_from_world
    (4, 4)."""
    centres = -np.einsum("fji,fj->fi", net.R, net.t)
    a_from_w = antenna_from_world(net.X[panel], centres, net.R[:, 0, :])
    ra, ta = a_from_w[:3, :3], a_from_w[:3, 3]
    net.X = net.X @ ra.T + ta
    net.t = net.t - np.einsum("fij,j->fi", net.R @ ra.T, ta)
    net.R = net.R @ ra.T
    return a_from_w


def _panel_covariance(
    net: Network,
    used: np.ndarray,
    panel: np.ndarray,
    bars: Sequence[ScaleBarSpec],
    point_of: dict[str, int],
    params: AdjustParams,
    rig_covariance: np.ndarray | None,
    distances: np.ndarray | None = None,
) -> _PanelCovariance:
    """sigma0 and, with `compute_covariance`, the panel points' covariance (with the
    calibration's and the bars' certificates' when they enter; `distances`: the bars observed
    in the adjustment, `condition_on_distances`)."""
    if not params.compute_covariance:  # sigma0 still gates the run; no uncertainty follows
        sigma0, redundancy = network_sigma0(net, used, params.refine_sensor_from_rig)
        return _PanelCovariance(None, sigma0, float("nan"), redundancy)
    cal_cov = rig_covariance if params.propagate_calibration else None
    cov = sparse_network_covariance(net, used, panel, params.refine_sensor_from_rig, cal_cov)
    observed = distances is not None and len(distances) >= 2
    bar_sigma = {} if observed else _bar_length_sigmas(cov.points, net.X, bars, point_of)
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
    points = cov.points
    if distances is not None and len(distances) >= 2:
        points = condition_on_distances(points, net.X, distances)
    if params.refine_sensor_from_rig and bar_rows:
        cov_panel = add_bar_scale_uncertainty_factored(points, net.X, panel, bar_rows)
    else:
        cov_panel = points.selected(panel)
    return _PanelCovariance(cov_panel, cov.sigma0, cov.calibration_share, cov.redundancy, bar_sigma)


def _bar_length_sigmas(
    points: FactoredCovariance,
    xyz: np.ndarray,
    bars: Sequence[ScaleBarSpec],
    point_of: dict[str, int],
) -> dict[int, float]:
    """bar_id -> sigma of the distance between its adjusted ends, mm: g^T C g with g the unit
    direction at end b and its negative at end a (first order), C the network points'
    covariance (calibration included when propagated). Bars whose ends were not adjusted are
    left out."""
    out: dict[int, float] = {}
    for b in bars:
        ia, ib = point_of.get(b.target_id_a), point_of.get(b.target_id_b)
        if ia is None or ib is None:
            continue
        d = xyz[ib] - xyz[ia]
        unit = d / max(float(np.linalg.norm(d)), 1e-12)
        g = np.zeros((3 * len(xyz), 1))
        g[3 * ia : 3 * ia + 3, 0] = -unit
        g[3 * ib : 3 * ib + 3, 0] = unit
        out[int(b.bar_id)] = float(np.sqrt(max(float((g.T @ points.times(g))[0, 0]), 0.0)))
    return out


def _points_table(
    net: Network,
    points: pd.DataFrame,
    refined: _Refined,
    panel: np.ndarray,
    bar_ids: set[str],
    n_img: dict[str, int],
    cov_panel: FactoredCovariance | None,
) -> tuple[pd.DataFrame, np.ndarray]:
    """(points3d in the reconstruction's target order, that order as positions in `panel`)."""
    targets = refined.targets
    point_of = {t: i for i, t in enumerate(targets)}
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
    return points3d, perm


def _calibration_uncertainty(
    free: tuple[str, ...], rig_covariance: np.ndarray | None, params: AdjustParams
) -> str:
    return (
        "adjusted: the refined intrinsics"
        + (" and relative pose" if params.refine_sensor_from_rig else "")
        + " are unknowns of the adjustment and of its covariance"
        if free and rig_covariance is None
        else "propagated"
        if rig_covariance is not None and params.propagate_calibration
        else "absent: not propagated (the rig calibration carries no covariance)"
        if rig_covariance is None
        else "not propagated (adjust.propagate_calibration = false)"
    )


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
    _check_inputs(bars, rig, images, tracks, params)
    free = free_intrinsics(params)
    solved = solve_rejecting(observations, images, rig, poses, tracks, points, params, free)
    model, excluded = solved.model, solved.excluded
    refined = _refine(solved, observations, params, free, bars)
    net, targets, stations, used = refined.net, refined.targets, refined.stations, refined.used

    bar_ids = bar_target_ids(bars)
    end_ids = {t for b in bars for t in (b.target_id_a, b.target_id_b)}  # bars and distances
    n_img = {str(k): int(v) for k, v in model.obs["target_id"].value_counts().items()}
    point_of = {t: i for i, t in enumerate(targets)}
    scaling = _scale_by_bars(net, bars, point_of, n_img, params, np.asarray(rig.t_mm))
    panel = np.array([i for i, t in enumerate(targets) if t not in bar_ids], dtype=int)
    if len(panel) < 3:
        raise InputError(f"only {len(panel)} panel targets were adjusted; need >= 3")
    a_from_w = _to_antenna_datum(net, panel)
    apply_network(model, net, targets, stations)

    cov = _panel_covariance(
        net, used, panel, bars, point_of, params, rig_covariance, refined.distances
    )
    final_rig = model_rig(model, rig, params)
    points3d, perm = _points_table(net, points, refined, panel, bar_ids, n_img, cov.covariance)
    ends_mm = {t: net.X[point_of[t]] for t in end_ids if t in point_of}
    seen = _images_seeing(tracks, observations, excluded, solved.img_station, set(stations))
    bars_df = evaluate_bars(bars, ends_mm, params.bar_gate, seen, cov.bar_sigma_mm)
    if refined.distances is not None and len(refined.distances) >= 2 and len(bars_df):
        note = "observed in the self-calibrating adjustment: no independent check"
        bars_df["detail"] = [f"{d}; {note}" if d else note for d in bars_df["detail"]]
    ecc = refined.ecc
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
        "sigma0": cov.sigma0,
        "redundancy": cov.redundancy,
        "covariance": "computed"
        if params.compute_covariance
        else "not computed (adjust.compute_covariance = false): no uncertainty",
        "iterations": solved.rounds,
        "weighted_steps": refined.steps,
        "n_observations": int(len(used)),
        "n_rejected": int(len(rejected)),
        "n_points": int(len(targets)),
        "n_panel_points": int(len(points3d)),
        "fixed_station": solved.fixed_station,
        "scale_source": scaling.note,
        # Self-calibrating: the bars entered the adjustment (their gates then check little).
        "bars_observed_in_adjustment": 0 if refined.distances is None else len(refined.distances),
        "scale": scale_kind(bars, params.refine_sensor_from_rig, scaling.scaled),
        "scale_factor": scaling.scale,
        "scale_factor_u": scaling.scale_u,
        "datum": DATUM_DESCRIPTION,
        "antenna_from_adjustment": a_from_w.tolist(),
        "rig_used": "self-calibrated" if free else "calibrated",
        "refine_sensor_from_rig": params.refine_sensor_from_rig,
        "eccentricity": _eccentricity_summary(ecc, params.eccentricity_passes),
        "rejection_bounded": solved.bounded,
        "calibration_uncertainty": _calibration_uncertainty(free, rig_covariance, params),
        "calibration_share_of_variance": cov.calibration_share,
        "per_image_intrinsics": image_offset_summary(net),
        "seconds": seconds,
    }
    qa = qa_table(params, summary, net, residuals, bars_df, points3d, poses, points, rig, final_rig)
    return AdjustResult(
        points3d=points3d,
        covariance=None if cov.covariance is None else cov.covariance.selected(perm),
        scale_bars=bars_df,
        residuals=residuals,
        rejected=rejected,
        poses=read_poses(model),
        qa=qa,
        summary=summary,
        rig=final_rig,
        model=model.reconstruction,
    )
