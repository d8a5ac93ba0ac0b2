"""Uncoded-target matching: epipolar geometry, tolerances from the data, ambiguity = no match."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from recon_sim import Sim, simulate

from ivmp_core.geometry.camera_model import CameraIntrinsics, Rig, default_rig
from ivmp_core.photogrammetry.matching import epipolar_tolerance_px, match_uncoded
from ivmp_core.photogrammetry.rays import epipolar_distance_px, prepare_views
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.registration import register_coded

RIG = default_rig("full")
PARAMS = ReconstructParams()


def test_epipolar_distance_is_zero_for_true_pairs_and_measures_an_offset_in_px() -> None:
    pinhole = CameraIntrinsics()
    rig = RIG.model_copy(update={"main": pinhole, "assistant": pinhole})
    rng = np.random.default_rng(0)
    pts = rng.uniform([-600, -400, 2000], [600, 400, 3000], (50, 3))  # main frame
    xm = pts[:, :2] / pts[:, 2:]
    pa = pts @ np.asarray(rig.R).T + np.asarray(rig.t_mm)
    xa = pa[:, :2] / pa[:, 2:]
    d = epipolar_distance_px(xm, xa, rig)
    assert np.abs(np.diag(d)).max() < 1e-8
    # Move each assistant point 1.5 px across its epipolar line: the distance is 1.5 px.
    t = np.asarray(rig.t_mm)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    lines = np.column_stack([xm, np.ones(50)]) @ (tx @ np.asarray(rig.R)).T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    moved = xa + 1.5 / pinhole.fx_px * normal
    np.testing.assert_allclose(np.diag(epipolar_distance_px(xm, moved, rig)), 1.5, rtol=1e-6)
    assert d.shape == (50, 50)


def _tolerance(sim: Sim, rig: Rig) -> float:
    views = prepare_views(sim.observations, sim.images, rig, 0.05)
    return epipolar_tolerance_px(views, rig, register_coded(views, rig, PARAMS), PARAMS)


def test_epipolar_tolerance_follows_the_calibration_quality() -> None:
    good = _tolerance(simulate("default", noise_px=0.015, seed=4), RIG)
    off = _tolerance(simulate("default", noise_px=0.015, seed=4, perturb=True), RIG)
    assert good == PARAMS.epipolar_min_tolerance_px  # 6 sigma of 0.02 px is below the floor
    assert off > 1.5 * good  # a 0.3 px calibration error shows in the coded pairs
    assert off <= PARAMS.max_tolerance_px


@pytest.fixture(scope="module")
def sim() -> Sim:
    return simulate("default", noise_px=0.05, seed=3)


def test_every_uncoded_observation_of_the_well_coded_stations_is_matched_correctly(
    sim: Sim,
) -> None:
    views = prepare_views(sim.observations, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    m = match_uncoded(views, RIG, reg, PARAMS)
    in_reg = np.isin(views.station, list(reg.poses))
    unc = (views.code < 0) & in_reg
    assert (m.track[unc] >= 0).all()
    truth = sim.truth_label
    for t in range(len(m.points)):
        assert len(set(truth[m.track == t])) == 1
    # One track per true target, found by epipolar pairs or by projection.
    assert len(m.points) == len(set(truth[unc]))
    assert set(m.how[unc]) == {"epipolar", "projection"}
    # The unregistered stations' observations are logged, not matched.
    logged = {e.row for e in m.log}
    assert logged == set(np.flatnonzero((views.code < 0) & ~in_reg).tolist())


def test_two_equally_good_candidates_are_no_match(sim: Sim) -> None:
    """A second detection 0.3 px from a target in one image: neither is guessed."""
    obs = sim.observations.copy()
    row = int(
        np.flatnonzero(obs["code_id"].isna().to_numpy() & (obs["image_id"] == "s010_main"))[0]
    )
    twin = obs.iloc[[row]].assign(u_px=obs.loc[row, "u_px"] + 0.3)
    obs = pd.concat([obs, twin], ignore_index=True)
    views = prepare_views(obs, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    m = match_uncoded(views, RIG, reg, PARAMS)
    new = len(obs) - 1
    assert m.track[row] < 0 and m.track[new] < 0
    reasons = {e.row: e for e in m.log}
    assert reasons[row].reason.startswith("ambiguous") and reasons[new].reason.startswith(
        "ambiguous"
    )
    # The target itself is still reconstructed from its other images.
    label = sim.truth_label[row]
    others = np.flatnonzero(sim.truth_label == label)
    assert (m.track[others[others != row]] >= 0).sum() >= 10


def test_projection_support_rejects_epipolar_ghosts(sim: Sim) -> None:
    """Many uncoded targets have two or more partners on their epipolar line (rows of
    targets along the baseline); back-projection support picks the right one every time."""
    views = prepare_views(sim.observations, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    m = match_uncoded(views, RIG, reg, PARAMS)
    truth = sim.truth_label
    several = []
    for s in reg.poses:
        rows = np.flatnonzero((views.code < 0) & (views.station == s))
        main, asst = rows[views.camera[rows] == 0], rows[views.camera[rows] == 1]
        d = epipolar_distance_px(views.xy[main], views.xy[asst], RIG)
        several += main[(d <= m.epipolar_tolerance_px).sum(axis=1) >= 2].tolist()
    assert len(several) >= 20
    for r in several:
        assert m.track[r] >= 0
        assert len(set(truth[m.track == m.track[r]])) == 1


def test_code_zero_or_missing_is_uncoded(sim: Sim) -> None:
    obs = sim.observations.copy()
    obs["code_id"] = obs["code_id"].fillna(0)
    views = prepare_views(obs, sim.images, RIG, 0.05)
    assert ((views.code < 0) == sim.observations["code_id"].isna().to_numpy()).all()
    assert (views.code[views.code >= 0] >= 1).all()
