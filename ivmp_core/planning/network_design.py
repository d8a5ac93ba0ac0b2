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
same is done for the calibration (`plate_campaign`, through `calibration.rig_quality.rig_std`).

The surface the Monte Carlo evaluates is the scene's declared antenna (design geometry and its
declared deformation), as a user would enter the CAD shape and expected form; the prediction
uses no measurement. Drawn about that noise-free surface, the Monte Carlo's bias is the
measurement's own (`predicted_u_mm`).

Where the 3x of issue 20 came from (rendered quick demos, seeds 1-4, `bench/prediction.py
--rendered`): the plate dots were assumed centred to 0.02 px where the rendered plate's residual
is 0.0074 px at quick and 0.0035 px at full resolution (the calibration's covariance 2.7x too
large in sd, 87-97 % of the predicted variance); the sigma model gave the RMS of extraction's
sigmas, 1.6x the information-equivalent one at 4-5 px and 1.2-1.3x above (`observation_sigma`);
and the Monte Carlo's bias term was divided by sqrt 2 - 1 twice (1.3x at quick). With the run's
own calibration covariance the prediction now gives the adjustment's u to 0.90-1.03 and its
per-axis sigmas to 0.98-1.04.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.flatness.coverage_interval import U_BIAS_FRACTION, FigureUncertainty
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.geometry.kinematics import invert
from ivmp_core.params import Params
from ivmp_core.photogrammetry.covariance import axis_sigmas, network_covariance
from ivmp_core.photogrammetry.network import (
    DISTORTION_NAMES,
    Network,
    observation_shapes,
    residuals_px,
)
from ivmp_core.planning.observation_sigma import SigmaModel, centre_covariance
from ivmp_core.planning.planned_observations import planned_observations
from ivmp_core.planning.plate_campaign import (  # noqa: F401 (re-exported)
    expected_calibration_covariance,
    plate_dot_sigma_px,
)
from ivmp_core.planning.reduced_covariance import reduced_network_covariance
from ivmp_core.planning.self_calibrated_covariance import (
    SELF_FREE_INTRINSICS,
    bar_rows,
    self_calibrated_covariance,
)
from ivmp_core.simulation.calibration_views import PlateParams, ViewParams
from ivmp_core.simulation.observations import ObservationNoise
from ivmp_core.simulation.scene import Scene

# World (x along, y depth, z up) -> antenna datum (x along, y up in the plane, z the normal
# towards the cameras, which stand at negative world y); `photogrammetry.datum`.
ANTENNA_FROM_WORLD_R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class PredictionParams(Params):
    """``[plan.predict]``: the sigma model, the calibration's plate-dot precision, the draws."""

    enabled: bool = True
    sigma: SigmaModel = SigmaModel()
    plate_sigma_px: float | None = Field(default=None, gt=0.0)
    """Set: every plate dot centred this well (px per coordinate; an observation-level
    campaign's noise). None: from the dots' planned image sizes (`plate_dot_sigma_px`)."""
    plate_floor_px: float = Field(default=0.0095, gt=0.0)
    """The rendered plate's a-posteriori dot residual (px per coordinate, the calibrate stage's
    ``rms_px`` / sqrt 2) is ``plate_floor_px * sqrt(mean(6 / d))`` over the dots' minor
    diameters d (px), an edge fit's sqrt law: 0.0074 px at quick resolution (d ~ 11 px, demo
    seeds 1-2) and 0.0035 px at full (d ~ 43 px, bench/calibration_honesty.py) both give
    0.0093-0.0098."""
    plate_sigma_factor: float = Field(default=1.0, ge=1.0)
    """A further factor on the expected dot residual (1 = the calibrate stage's own model).
    The rendered plate calibration's understatement (chi2 / dof 1.51 from the residuals alone)
    is carried by the calibrate stage's centring floor, which the expected covariance adds as
    the calibrate stage does (`plate_campaign`), so it is not counted here again."""
    draws: int = Field(default=200, ge=50, le=20000)
    seed: int = Field(default=0, ge=0)
    calibration_mode: Literal["campaign", "self"] = "campaign"
    """Which calibration the prediction assumes (`calibrate.mode`): campaign, the plate
    campaign's expected covariance as consider parameters; self, the adjustment calibrates
    the rig (`self_calibrated_covariance`: no plate, no prior, the bars' scale)."""
    free_distortion: bool = False
    """The adjustment self-calibrates distortion on the job (`adjust.refine_distortion`, on for
    a designed plan): k1, k2, p1, p2, k3 of both cameras are unknowns of the predicted network,
    and the campaign's covariance is propagated for the rest (focal lengths, principal points,
    relative pose)."""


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


def predicted_network(
    scene: Scene,
    rig: Rig,
    world_from_rig: Mapping[int, np.ndarray],
    sigma: SigmaModel,
    self_calibrating: bool = False,
    free_distortion: bool = False,
) -> tuple[Network, np.ndarray, np.ndarray]:
    """The network the plan would give (true = design geometry: the targets seen from 2 or
    more stations), its panel points (network indices) and each network point's scene index.
    ``self_calibrating``: every intrinsic and the relative pose are unknowns of the network
    (`self_calibrated_covariance`), the datum then has 7 parameters. ``free_distortion``: the
    distortion terms of both cameras are unknowns (`PredictionParams.free_distortion`)."""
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
        free_intrinsics=(
            SELF_FREE_INTRINSICS
            if self_calibrating
            else (DISTORTION_NAMES, DISTORTION_NAMES)
            if free_distortion
            else ((), ())
        ),
        refine_sensor=self_calibrating,
    )
    net.uv = -residuals_px(net)  # the exact projections of the design geometry
    m = net.n_params
    redundancy = 2 * len(obs) - m + (7 if self_calibrating else 6)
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
    the variance."""

    covariance_mm2: np.ndarray
    xyz_mm: np.ndarray
    index: np.ndarray
    n_obs: np.ndarray
    n_observations: int
    calibration_share: float


def panel_covariance(
    scene: Scene,
    rig: Rig,
    world_from_rig: Mapping[int, np.ndarray],
    sigma: SigmaModel,
    calibration_cov: np.ndarray | None,
    *,
    fast: bool = False,
    self_calibrating: bool = False,
    free_distortion: bool = False,
) -> PanelCovariance:
    """The predicted covariance of the panel targets (no Monte Carlo; see `predict`).

    ``fast``: by pose elimination (`reduced_covariance`, 2-4x faster on designed plans), equal
    to the default dense form (the adjust stage's `network_covariance`) to 1e-13 relative.
    The design search ranks its moves on the fast form; the prediction (`predict`) keeps the
    dense one, so that what the plan stage reports is the adjust stage's covariance to the bit
    (the Monte Carlo's symmetric square root moves the draws only by the round-off between the
    two, far below the 200 draws' 5 %).

    ``self_calibrating``: the rig calibrates itself in the adjustment (`calibrate.mode =
    "self"`, `self_calibrated_covariance`); ``calibration_cov`` and ``fast`` are then unused.
    ``free_distortion``: distortion self-calibrated on the job (`PredictionParams`)."""
    net, panel, keep = predicted_network(
        scene, rig, world_from_rig, sigma, self_calibrating, free_distortion
    )
    used = np.arange(len(net.uv))
    if self_calibrating:
        world = self_calibrated_covariance(net, panel, bar_rows(scene, keep))
        share = 0.0
        at = 3 * np.arange(len(panel))[:, None]
    else:
        form = reduced_network_covariance if fast else network_covariance
        cov = form(net, used, panel, False, calibration_cov)
        world, share = cov.points_mm2, float(cov.calibration_share)
        at = 3 * panel[:, None]
    scene_panel = keep[panel]
    # ANTENNA_FROM_WORLD_R on each point's block, as a signed permutation of the coordinates
    # (the same numbers as the block-diagonal product, without its dense 3P x 3P matmuls).
    perm = np.argmax(np.abs(ANTENNA_FROM_WORLD_R), axis=1)
    sign = ANTENNA_FROM_WORLD_R[np.arange(3), perm]
    rows = (at + perm).reshape(-1)
    signs = np.tile(sign, len(panel))
    c_panel = world[np.ix_(rows, rows)] * signs[:, None] * signs[None, :]
    c_panel = 0.5 * (c_panel + c_panel.T)
    centre = scene.centre_mm[scene_panel]
    xyz = (centre - centre.mean(axis=0)) @ ANTENNA_FROM_WORLD_R.T
    return PanelCovariance(
        c_panel,
        xyz,
        scene_panel,
        np.bincount(net.point, minlength=len(net.X))[panel].astype(np.int64),
        int(len(net.uv)),
        share,
    )


def predicted_u_mm(fig: FigureUncertainty) -> float:
    """The flatness u a measurement would have, from the Monte Carlo on the noise-free design.

    The flatness stage's u combines the draws' spread with the bias correction's uncertainty,
    U_BIAS_FRACTION x the bias, which it estimates as BIAS_SCALE x b_mc because its draws add a
    second dose of noise on top of noisy points. Drawn about the noise-free design, the draws
    carry one dose, so their mean excess ``mc_bias_mm`` is the measurement's bias itself:
    scaling it again (as the stage's summary does; then by 1 / (sqrt 2 - 1)) overstated the
    prediction 1.3x at quick resolution (rendered demos, 20 seeds: predicted 0.045 against a
    spread of 0.033 mm).
    """
    u_bias = U_BIAS_FRACTION * max(fig.mc_bias_mm, 0.0)
    return float(np.hypot(fig.u_mc_mm, u_bias))


def monte_carlo_u_mm(pc: PanelCovariance, params: PredictionParams) -> float:
    """The predicted flatness u of a panel covariance (`predicted_u_mm` of its Monte Carlo).

    A fixed number of draws: a prediction is not a verdict, and 200 draws give u to ~5 % (the
    stage's adaptive doubling would make 4x as many to settle its interval's ends). The draws
    are ``params.seed``'s standard normals through the covariance's symmetric square root
    (`flatness.uncertainty.covariance_factor`), which is continuous in the covariance: two
    designs' u differ by their covariances, not by 5 % of sampling noise each (common random
    numbers), which is what lets the design search rank its moves by this u."""
    mc = UncertaintyParams(draws=params.draws, seed=params.seed, adaptive=False)
    fig = flatness_uncertainty(pc.xyz_mm, mc, covariance_mm2=pc.covariance_mm2)
    return predicted_u_mm(fig.get("all", "exact"))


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
            ``calibration_cov`` given: that (24, 24) covariance instead. Neither is used when
            ``params.calibration_mode`` is "self".
    Raises:
        InputError: a plan whose targets cannot all be measured, or that is not determined.
    """
    t0 = time.perf_counter()
    self_cal = params.calibration_mode == "self"
    cal = (
        calibration_cov
        if calibration_cov is not None or self_cal
        else expected_calibration_covariance(
            rig, plate, views, plate_dot_sigma_px(rig, plate, views, params)
        )
    )
    pc = panel_covariance(
        scene,
        rig,
        world_from_rig,
        params.sigma,
        cal,
        self_calibrating=self_cal,
        free_distortion=params.free_distortion,
    )
    c_panel, xyz, panel = pc.covariance_mm2, pc.xyz_mm, pc.index
    u_mm = monte_carlo_u_mm(pc, params)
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
        flatness_u_mm=u_mm,
        n_observations=pc.n_observations,
        weakest_mode=mode,
        worst=worst,
        calibration_share=pc.calibration_share,
        seconds=time.perf_counter() - t0,
    )
