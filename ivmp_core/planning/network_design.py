"""Predict a plan's point covariance and flatness uncertainty before any image is taken.

Pre-analysis (first-order network design): the planned stations' poses, the targets projected
into every planned image with the measurability rules of the observation-level simulation
(`simulation.observations`: inside the frame, dot >= 4 px, incidence), each observation
weighted by extraction's measured precision for its size and obliquity (`observation_sigma`),
the rig constraint and the calibration campaign's expected covariance. The covariance is formed
by exactly the functions the adjust stage uses (`photogrammetry.network.Network`,
`photogrammetry.covariance.network_covariance`, calibration consider-parameters included), so
prediction and adjustment agree by construction; then the flatness Monte Carlo of
`flatness.uncertainty` turns it into ``predicted_flatness_u_mm``.

The a-posteriori factor: `network_covariance` scales by sigma0^2 estimated from the residuals.
A predicted network has none, so each observation is given a synthetic residual whose whitened
size makes sigma0 exactly 1 (the stated sigmas are taken as true: the a-priori prediction). The
same is done for the calibration (`calibration.rig_quality.rig_std`).

The surface the Monte Carlo evaluates is the scene's declared antenna (design geometry and its
declared deformation), as a user would enter the CAD shape and expected form; the prediction
uses no measurement.

The predicted network, its normal equations and the propagation to the flatness are one
computation (~410 lines) that must stay identical in its assumptions to the adjustment it
predicts; it is not split so that they are checked side by side.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd
from pydantic import Field

from ivmp_core.calibration.rig_quality import rig_std
from ivmp_core.errors import InputError
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
from ivmp_core.geometry.camera_model import CAMERAS, Rig, project
from ivmp_core.geometry.kinematics import invert
from ivmp_core.params import Params
from ivmp_core.photogrammetry.covariance import axis_sigmas, network_covariance
from ivmp_core.photogrammetry.network import Network, observation_shapes, residuals_px
from ivmp_core.planning.observation_sigma import SigmaModel, centre_covariance
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams, plate_views
from ivmp_core.simulation.observations import ObservationNoise
from ivmp_core.simulation.scene import Scene

# World (x along, y depth, z up) -> antenna datum (x along, y up in the plane, z the normal
# towards the cameras, which stand at negative world y); `photogrammetry.datum`.
ANTENNA_FROM_WORLD_R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class PredictionParams(Params):
    """``[plan.predict]``: the sigma model, the calibration's plate-dot precision, the draws."""

    enabled: bool = True
    sigma: SigmaModel = SigmaModel()
    plate_sigma_px: float = Field(default=0.02, gt=0.0)
    """Plate dots (28 mm, ~40-55 px) centred this well; bench/accuracy's assumption."""
    draws: int = Field(default=200, ge=50, le=20000)
    seed: int = Field(default=0, ge=0)


@dataclass(frozen=True)
class Prediction:
    """A plan's predicted precision.

    ``points``: per panel target (scene order) ``target_id`` str, ``x_mm, y_mm`` (antenna
    datum position), ``sx_mm, sy_mm, sz_mm`` (antenna datum axes), ``mode_mm`` (the weakest
    normal-direction mode's 1-sigma displacement of the point, plane removed), ``n_obs`` int.
    ``covariance_mm2`` (3P, 3P) antenna datum, panel targets in ``points`` order.
    ``flatness_u_mm``: the flatness stage's standard uncertainty of the minimum zone;
    ``weakest_mode``: sigma_mm, share (of the normal variance), shape (label), fit fractions;
    ``worst``: where sz is largest; ``seconds``: time taken.
    """

    points: pd.DataFrame
    covariance_mm2: np.ndarray
    flatness_u_mm: float
    n_observations: int
    weakest_mode: dict[str, object]
    worst: dict[str, float | str]
    calibration_share: float
    seconds: float


def _unit_sigma0_residuals(shape: np.ndarray | None, sigma: np.ndarray, size: float) -> np.ndarray:
    """(n, 2) raw residuals, px, whose whitened components are all ``size``."""
    w = np.full((len(sigma), 2), size)
    if shape is not None:
        w = np.einsum("nij,nj->ni", np.linalg.inv(shape), w)
    return w * sigma[:, None]


def expected_calibration_covariance(
    rig: Rig, plate: PlateParams, views: ViewParams, sigma_px: float
) -> np.ndarray:
    """The (24, 24) covariance (`rig_quality` order) a plate campaign of ``views`` would give.

    The same linearisation as the calibrate stage's (`rig_std`), at the true solution, with
    every dot seen in both cameras and the stated ``sigma_px`` as its a-posteriori sigma.
    """
    if views.n_views < 3:
        raise InputError(f"a plate campaign needs at least 3 views, got {views.n_views}")
    jj, ii = np.divmod(np.arange(plate.cols * plate.rows), plate.cols)
    obj = np.column_stack([ii * plate.spacing_mm, jj * plate.spacing_mm, np.zeros(len(ii))])
    height = (plate.rows - 1) * plate.spacing_mm + 2 * plate.border_mm
    world_from_board = np.eye(4)
    world_from_board[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    world_from_board[:3, 3] = [
        plate.border_mm,
        0.0,
        plate.stand_height_mm + height - plate.border_mm,
    ]
    dots_w = obj @ world_from_board[:3, :3].T + world_from_board[:3, 3]
    n_res = 2 * 2 * len(obj) * views.n_views
    n_par = 2 * 9 + 6 + 6 * views.n_views
    size = sigma_px * np.sqrt((n_res - n_par) / n_res)
    main_px: list[np.ndarray] = []
    asst_px: list[np.ndarray] = []
    rvecs: list[np.ndarray] = []
    tvecs: list[np.ndarray] = []
    signs = np.where(np.arange(2 * len(obj)).reshape(-1, 2) % 2 == 0, 1.0, -1.0)
    for view in plate_views(rig, plate, views):
        rig_from_world = invert(view.world_from_rig)
        for cam, out in (("main", main_px), ("assistant", asst_px)):
            uv, _ = project(dots_w, rig.cam_from_rig(cam) @ rig_from_world, rig.intrinsics(cam))
            out.append(uv + size * signs)
        main_from_board = rig_from_world @ world_from_board
        rvecs.append(cv2.Rodrigues(main_from_board[:3, :3])[0].ravel())
        tvecs.append(main_from_board[:3, 3])
    cams = tuple(
        (rig.intrinsics(c).matrix, np.asarray(rig.intrinsics(c).dist, float)) for c in CAMERAS
    )
    a_from_m = rig.assistant_from_main
    std = rig_std(
        [obj] * len(rvecs),
        main_px,
        asst_px,
        cams[0],
        cams[1],
        cv2.Rodrigues(a_from_m[:3, :3])[0].ravel(),
        a_from_m[:3, 3],
        rvecs,
        tvecs,
    )
    return std.covariance


def planned_observations(
    scene: Scene, rig: Rig, world_from_rig: Mapping[int, np.ndarray], rules: ObservationNoise
) -> pd.DataFrame:
    """Every target a planned image would measure (no rendering, vectorised).

    The measurability rules are the observation-level simulation's (`ObservationNoise`:
    border, minor diameter, incidence); the image ellipse is the linearised projection of the
    dot (its semi-axes are the singular values of d(uv)/d(dot plane) times the radius), which
    differs from `render.ellipse_truth`'s exact conic by the perspective second order only.

    Returns:
        station_id, camera ('main'|'assistant'), point (index into the scene's targets)
        int64/str; semi_major_px, semi_minor_px, angle_deg float64.
    """
    cos_max = np.cos(np.radians(rules.max_incidence_deg))
    out = []
    for station_id in sorted(world_from_rig):
        rig_from_world = invert(np.asarray(world_from_rig[station_id], dtype=float))
        for cam in CAMERAS:
            intr = rig.intrinsics(cam)
            cfw = rig.cam_from_rig(cam) @ rig_from_world
            r = cfw[:3, :3]
            c = scene.centre_mm @ r.T + cfw[:3, 3]
            n = scene.normal @ r.T
            rng = np.linalg.norm(c, axis=1)
            cos_inc = -np.einsum("ij,ij->i", c, n) / rng
            uv, depth = project(scene.centre_mm, cfw, intr)
            z = np.where(c[:, 2] > 1.0, c[:, 2], np.nan)
            # d(x, y)/d(camera point) of the pinhole, then the dot's in-plane basis (radius r).
            e1 = scene.axis_x @ r.T
            e2 = np.cross(n, e1)
            jac = np.zeros((len(c), 2, 3))
            jac[:, 0, 0] = intr.fx_px / z
            jac[:, 0, 2] = -intr.fx_px * c[:, 0] / z**2
            jac[:, 1, 1] = intr.fy_px / z
            jac[:, 1, 2] = -intr.fy_px * c[:, 1] / z**2
            a = (
                np.einsum("nij,njk->nik", jac, np.stack([e1, e2], 2))
                * scene.radius_mm[:, None, None]
            )
            a = np.nan_to_num(a)
            u_svd, s_svd, _ = np.linalg.svd(a)
            major, minor = s_svd[:, 0], s_svd[:, 1]
            b = rules.border_px
            with np.errstate(invalid="ignore"):
                seen = (
                    (depth > 0)
                    & (uv[:, 0] - major >= b)
                    & (uv[:, 0] + major <= intr.width_px - 1 - b)
                    & (uv[:, 1] - major >= b)
                    & (uv[:, 1] + major <= intr.height_px - 1 - b)
                    & (2.0 * minor >= rules.min_diameter_px)
                    & (cos_inc >= cos_max)
                )
            idx = np.flatnonzero(seen)
            out.append(
                pd.DataFrame(
                    {
                        "station_id": np.int64(station_id),
                        "camera": cam,
                        "point": idx.astype(np.int64),
                        "semi_major_px": major[idx],
                        "semi_minor_px": minor[idx],
                        "angle_deg": np.degrees(np.arctan2(u_svd[idx, 1, 0], u_svd[idx, 0, 0])),
                    }
                )
            )
    return pd.concat(out, ignore_index=True)


def predicted_network(
    scene: Scene, rig: Rig, world_from_rig: Mapping[int, np.ndarray], sigma: SigmaModel
) -> tuple[Network, np.ndarray, np.ndarray]:
    """The network the plan would give (true = design geometry: the targets seen from 2 or
    more stations), its panel points (network indices) and each network point's scene index."""
    obs = planned_observations(scene, rig, world_from_rig, ObservationNoise())
    # A target seen from fewer than 2 stations is left out (one image pair alone would hang
    # on the rig baseline and may leave its station disconnected from the network).
    pairs = obs.drop_duplicates(["point", "station_id"])["point"]
    seen = np.bincount(pairs, minlength=len(scene.target_id))
    keep = np.flatnonzero(seen >= 2)
    panel = np.flatnonzero(scene.kind[keep] == "panel")
    if len(panel) < 4:
        raise InputError(
            f"the plan would measure only {len(panel)} panel targets from 2 or more stations: "
            "no flatness can be predicted"
        )
    obs = obs[seen[obs["point"].to_numpy()] >= 2].reset_index(drop=True)
    obs["point"] = np.searchsorted(keep, obs["point"].to_numpy())
    sig, cov = centre_covariance(
        obs["semi_major_px"].to_numpy(float),
        obs["semi_minor_px"].to_numpy(float),
        obs["angle_deg"].to_numpy(float),
        sigma,
    )
    stations = sorted(set(obs["station_id"].tolist()))  # a station that measures nothing is dropped
    frame_of = {s: i for i, s in enumerate(stations)}
    poses = [invert(np.asarray(world_from_rig[s], dtype=float)) for s in stations]
    intr = [
        [c.fx_px, c.fy_px, c.cx_px, c.cy_px, *c.dist] for c in (rig.intrinsics(n) for n in CAMERAS)
    ]
    net = Network(
        R=np.stack([p[:3, :3] for p in poses]),
        t=np.stack([p[:3, 3] for p in poses]),
        assistant_from_main=rig.assistant_from_main,
        intrinsics=np.asarray(intr, dtype=float),
        X=np.asarray(scene.centre_mm, dtype=float)[keep].copy(),
        frame=np.array([frame_of[int(s)] for s in obs["station_id"]], dtype=np.int64),
        camera=(obs["camera"].to_numpy() == "assistant").astype(np.int64),
        point=obs["point"].to_numpy(dtype=np.int64),
        uv=np.zeros((len(obs), 2)),
        sigma=sig,
        shape=observation_shapes(cov, sig),
    )
    net.uv = -residuals_px(net)  # the exact projections of the design geometry
    m = net.n_params
    redundancy = 2 * len(obs) - m + 6
    if redundancy <= 0:
        raise InputError(f"{len(obs)} predicted observations cannot determine {m} unknowns")
    net.uv += _unit_sigma0_residuals(net.shape, sig, np.sqrt(redundancy / (2 * len(obs))))
    return net, panel, keep


def _weakest_mode(xy: np.ndarray, cov_z: np.ndarray) -> tuple[dict[str, object], np.ndarray]:
    """Leading eigenvector of the normal-coordinate covariance after removing a plane."""
    design = np.column_stack([np.ones(len(xy)), xy])
    q, _ = np.linalg.qr(design)
    proj = np.eye(len(xy)) - q @ q.T
    c = proj @ cov_z @ proj
    lam, vec = np.linalg.eigh(0.5 * (c + c.T))
    v = vec[:, -1] * np.sqrt(max(lam[-1], 0.0))
    span = np.ptp(xy, axis=0)
    u = (xy - xy.mean(axis=0)) / np.where(span > 0, span, 1.0)
    shapes = {
        "bending along the panel": u[:, 0] ** 2,
        "bending across the panel": u[:, 1] ** 2,
        "twist": u[:, 0] * u[:, 1],
        "wave along the panel": u[:, 0] ** 3,
    }
    fits = {}
    for name, f in shapes.items():
        f = proj @ f
        fits[name] = float((f @ v) ** 2 / max((f @ f) * (v @ v), 1e-300))
    label = max(fits, key=lambda k: fits[k])
    if fits[label] < 0.5:
        label = "irregular"
    info: dict[str, object] = {
        "sigma_mm": float(np.abs(v).max()),
        "share": float(lam[-1] / max(lam.clip(0).sum(), 1e-300)),
        "shape": label,
        "fit": fits,
    }
    return info, v


@dataclass(frozen=True)
class PanelCovariance:
    """``covariance_mm2`` (3P, 3P) of the panel targets in the antenna datum; ``xyz_mm`` (P, 3)
    their design positions (centred, antenna axes); ``index`` (P,) into the scene's targets;
    ``n_obs`` (P,) predicted observations; ``n_observations`` in all; the calibration's share of
    the variance; ``proxy_mm``: RMS normal sigma after removing a plane (design's fast score)."""

    covariance_mm2: np.ndarray
    xyz_mm: np.ndarray
    index: np.ndarray
    n_obs: np.ndarray
    n_observations: int
    calibration_share: float
    proxy_mm: float


def panel_covariance(
    scene: Scene,
    rig: Rig,
    world_from_rig: Mapping[int, np.ndarray],
    sigma: SigmaModel,
    calibration_cov: np.ndarray | None,
) -> PanelCovariance:
    """The predicted covariance of the panel targets (no Monte Carlo; see `predict`)."""
    net, panel, keep = predicted_network(scene, rig, world_from_rig, sigma)
    cov = network_covariance(net, np.arange(len(net.uv)), panel, False, calibration_cov)
    scene_panel = keep[panel]
    rows = (3 * panel[:, None] + np.arange(3)).reshape(-1)
    block = np.kron(np.eye(len(panel)), ANTENNA_FROM_WORLD_R)
    c_panel = block @ cov.points_mm2[np.ix_(rows, rows)] @ block.T
    c_panel = 0.5 * (c_panel + c_panel.T)
    centre = scene.centre_mm[scene_panel]
    xyz = (centre - centre.mean(axis=0)) @ ANTENNA_FROM_WORLD_R.T
    q, _ = np.linalg.qr(np.column_stack([np.ones(len(panel)), xyz[:, :2]]))
    cz = c_panel[2::3, 2::3]
    proxy = float(np.sqrt(max(np.trace(cz) - np.trace(q.T @ cz @ q), 0.0) / len(panel)))
    return PanelCovariance(
        c_panel,
        xyz,
        scene_panel,
        np.bincount(net.point, minlength=len(net.X))[panel].astype(np.int64),
        int(len(net.uv)),
        float(cov.calibration_share),
        proxy,
    )


def predict(
    scene: Scene,
    rig: Rig,
    world_from_rig: Mapping[int, np.ndarray],
    params: PredictionParams,
    plate: PlateParams,
    views: ViewParams,
    *,
    calibration_cov: np.ndarray | None = None,
) -> Prediction:
    """Predicted precision of measuring ``scene`` from the stations ``world_from_rig``.

    Args:
        world_from_rig: station_id -> (4, 4) planned pose of the rig, mm (`planned_pose`).
        plate, views: the calibration campaign (its expected covariance is propagated);
            ``calibration_cov`` given: that (24, 24) covariance instead.
    Raises:
        InputError: a plan whose targets cannot all be measured, or that is not determined.
    """
    t0 = time.perf_counter()
    cal = (
        calibration_cov
        if calibration_cov is not None
        else expected_calibration_covariance(rig, plate, views, params.plate_sigma_px)
    )
    pc = panel_covariance(scene, rig, world_from_rig, params.sigma, cal)
    c_panel, xyz, panel = pc.covariance_mm2, pc.xyz_mm, pc.index
    unc = flatness_uncertainty(
        xyz, UncertaintyParams(draws=params.draws, seed=params.seed), covariance_mm2=c_panel
    )
    sig = axis_sigmas(c_panel)
    mode, v = _weakest_mode(xyz[:, :2], c_panel[2::3, 2::3])
    k = int(np.argmax(sig[:, 2]))
    points = pd.DataFrame(
        {
            "target_id": scene.target_id[panel].astype(str),
            "x_mm": xyz[:, 0],
            "y_mm": xyz[:, 1],
            "sx_mm": sig[:, 0],
            "sy_mm": sig[:, 1],
            "sz_mm": sig[:, 2],
            "mode_mm": v,
            "n_obs": pc.n_obs,
        }
    )
    worst: dict[str, float | str] = {
        "target_id": str(scene.target_id[panel][k]),
        "x_mm": float(xyz[k, 0]),
        "y_mm": float(xyz[k, 1]),
        "sz_mm": float(sig[k, 2]),
    }
    return Prediction(
        points=points,
        covariance_mm2=c_panel,
        flatness_u_mm=float(unc.get("all", "exact").u_mm),
        n_observations=pc.n_observations,
        weakest_mode=mode,
        worst=worst,
        calibration_share=pc.calibration_share,
        seconds=time.perf_counter() - t0,
    )
