"""Station registration from coded targets, and guided registration of weakly coded stations."""

from __future__ import annotations

import numpy as np
import pytest
from recon_sim import Sim, pose_errors, simulate

from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.geometry.kinematics import rotation_from_rotvec, transform
from ivmp_core.photogrammetry.guided_registration import _line_pose, register_guided
from ivmp_core.photogrammetry.matching import match_uncoded
from ivmp_core.photogrammetry.rays import prepare_views
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.reconstruction import _poses_table
from ivmp_core.photogrammetry.registration import images_off_rig, register_coded

RIG = default_rig("full")
PARAMS = ReconstructParams()


@pytest.fixture(scope="module")
def sim() -> Sim:
    return simulate("default", noise_px=0.05, seed=3)


def _coded_in_both(sim: Sim) -> dict[int, int]:
    st = sim.images.set_index("image_id")["station_id"]
    cam = sim.images.set_index("image_id")["camera"]
    o = sim.observations[sim.observations["code_id"].notna()]
    per = o.assign(s=o["image_id"].map(st), c=o["image_id"].map(cam))
    both = per.groupby(["s", "code_id"])["c"].nunique() == 2
    return both.groupby(level=0).sum().astype(int).to_dict()


def test_coded_registration_places_the_well_coded_stations(sim: Sim) -> None:
    views = prepare_views(sim.observations, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    both = _coded_in_both(sim)
    # The first station sees the most coded targets in both cameras; it is the world frame.
    assert both[reg.first_station] == max(both.values())
    np.testing.assert_array_equal(reg.poses[reg.first_station], np.eye(4))
    assert reg.rig_fit_rms_px < 0.1
    # Stations 4 and 5 see 3 coded targets (collinear): not placed by RANSAC, with a reason.
    assert set(reg.reasons) == {4, 5}
    assert all("sees 3 coded targets" in r for r in reg.reasons.values())
    poses = _poses_table(views, reg)
    assert (~poses["registered"]).sum() == 2 and poses["reason"].notna().sum() == 2
    centre_mm, rot_deg, _ = pose_errors(poses, sim)
    # The observations carry the targets' perspective eccentricity (up to ~0.08 px), which
    # registration does not model (the adjustment corrects it): 2.2 mm on the weakest station.
    assert centre_mm.max() < 3.0 and rot_deg.max() < 0.06
    # Every coded observation of the registered stations supports its point.
    reg_rows = np.isin(views.station, list(reg.poses)) & (views.code >= 0)
    assert reg.coded_used[reg_rows].all() and not reg.rejected


def test_guided_registration_places_the_collinear_stations(sim: Sim) -> None:
    views = prepare_views(sim.observations, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    match = match_uncoded(views, RIG, reg, PARAMS)
    known = np.vstack([np.array(list(reg.coded_points.values())), match.points])
    added = register_guided(
        views, RIG, reg, known, PARAMS, match.epipolar_tolerance_px, match.projection_tolerance_px
    )
    assert added == [4, 5] and not reg.reasons
    assert all(reg.method[s] == "coded+guided" and reg.n_inliers[s] >= 20 for s in added)
    centre_mm, rot_deg, _ = pose_errors(_poses_table(views, reg), sim)
    # The observations carry the targets' perspective eccentricity (up to ~0.08 px), which
    # registration does not model (the adjustment corrects it): 2.2 mm on the weakest station.
    assert centre_mm.max() < 3.0 and rot_deg.max() < 0.06


def test_line_pose_votes_the_free_angle() -> None:
    """Collinear coded points leave a rotation about their line; stereo points fix it."""
    rng = np.random.default_rng(2)
    world_from_rig = transform(rotation_from_rotvec([0.3, -1.1, 0.4]), [500.0, -2000.0, 900.0])
    line = np.outer(np.linspace(-800, 800, 3), [1.0, 0.0, 0.0]) + [0.0, 0.0, 2500.0]
    rig_pts = np.vstack([line, rng.uniform([-1500, -900, 2200], [1500, 900, 2800], (40, 3))])
    world = rig_pts @ world_from_rig[:3, :3].T + world_from_rig[:3, 3]
    hyp = np.vstack([rig_pts[3:] + rng.normal(0, 0.1, (40, 3)), rng.uniform(-3000, 3000, (80, 3))])
    got, votes = _line_pose(line, world[:3], hyp, world[3:], tol_mm=2.0)
    assert got is not None and votes >= 30
    err = got[:3, :3] @ world_from_rig[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(err) - 1) / 2, -1, 1))) < 0.01
    assert np.abs(got[:3, 3] - world_from_rig[:3, 3]).max() < 1.0
    # Without stereo points that match anything there is no angle to find.
    none, n = _line_pose(line, world[:3], rng.uniform(-1e5, -9e4, (10, 3)), world[3:], 2.0)
    assert none is None and n == 0


def test_a_station_with_scrambled_codes_is_reported_not_dropped(sim: Sim) -> None:
    obs = sim.observations.copy()
    st = sim.images.set_index("image_id")["station_id"]
    rows = np.flatnonzero((obs["image_id"].map(st) == 10).to_numpy() & obs["code_id"].notna())
    codes = obs.loc[rows, "code_id"].to_numpy()
    obs.loc[rows, "code_id"] = np.roll(codes, 5)  # every code read wrong
    views = prepare_views(obs, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    assert 10 not in reg.poses
    assert "RANSAC" in reg.reasons[10] or "inconsistent" in reg.reasons[10]
    assert len(reg.poses) == 21  # 24 - station 10 - the two collinear ones


def test_mispaired_images_are_named_as_a_pairing_problem_not_the_calibration(sim: Sim) -> None:
    from ivmp_core.errors import InputError

    both = _coded_in_both(sim)
    first = max(both, key=lambda s: (both[s], -s))  # the station registration starts from
    other = first + 1 if first + 1 in both else first - 1
    images = sim.images.copy()
    assistant = images["camera"] == "assistant"
    # Its assistant image swapped with a neighbour's (a camera's files sorted differently).
    for a, b in ((first, other), (other, first)):
        images.loc[assistant & (sim.images["station_id"] == a), "station_id"] = b
    views = prepare_views(sim.observations, images, RIG, 0.05)
    # Issue 18: the run does not abort; another station starts it, the two are named.
    reg = register_coded(views, RIG, PARAMS)
    assert reg.first_station not in (first, other) and set(reg.first_skipped) == {first}
    assert {first, other} <= set(reg.pairing_suspects)
    hint = reg.pairing_hint or ""
    assert "pairing of main and assistant images may be wrong" in hint
    assert f"{first} (" in hint and f"{other} (" in hint and "calibration" not in hint
    # A rig from other cameras fits no station: that is still the calibration's message.
    tilt = rotation_from_rotvec(np.radians([1.0, 0.0, 0.0])) @ np.asarray(RIG.R)
    wrong = RIG.model_copy(update={"R": tuple(tuple(float(v) for v in r) for r in tilt)})
    with pytest.raises(InputError, match="is the calibration from these cameras"):
        register_coded(prepare_views(sim.observations, sim.images, wrong, 0.05), wrong, PARAMS)


def test_a_first_station_with_a_broken_fit_does_not_abort_the_run(sim: Sim) -> None:
    """Issue 18: two codes swapped in the best station's main image break its rig fit; the
    network starts from the next best station and places the broken one later, right."""
    both = _coded_in_both(sim)
    first = max(both, key=lambda s: (both[s], -s))
    obs = sim.observations.copy()
    st = sim.images.set_index("image_id")["station_id"]
    cam = sim.images.set_index("image_id")["camera"]
    rows = np.flatnonzero(
        obs["code_id"].notna().to_numpy()
        & (obs["image_id"].map(st) == first).to_numpy()
        & (obs["image_id"].map(cam) == "main").to_numpy()
    )
    obs.loc[rows[:2], "code_id"] = obs.loc[rows[:2], "code_id"].to_numpy()[::-1]
    views = prepare_views(obs, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    rest = {s: n for s, n in both.items() if s != first}
    assert reg.first_station == max(rest, key=lambda s: (rest[s], -s))
    assert list(reg.first_skipped) == [first] and reg.first_skipped[first] > 1.0
    assert reg.rig_fit_rms_px < 0.1
    assert first in reg.poses and reg.method[first] == "coded"
    # The two misread rows are rejected, not used; the station's pose is right.
    assert set(rows[:2].tolist()) <= set(reg.rejected) and not reg.coded_used[rows[:2]].any()
    assert set(reg.reasons) == {4, 5}
    centre_mm, rot_deg, _ = pose_errors(_poses_table(views, reg), sim)
    assert centre_mm.max() < 3.0 and rot_deg.max() < 0.06


def test_a_mispaired_later_station_is_named_with_its_rms(sim: Sim) -> None:
    """Issue 21: the pairing hint fires for any station, not only the first one."""
    first = register_coded(prepare_views(sim.observations, sim.images, RIG, 0.05), RIG, PARAMS)
    assert not first.pairing_suspects and first.pairing_hint is None  # the correct pairing
    a, b = 10, 20  # neither is the first station (checked below)
    images = sim.images.copy()
    assistant = images["camera"] == "assistant"
    # One assistant image swapped between two later stations (a camera's files out of order).
    for x, y in ((a, b), (b, a)):
        images.loc[assistant & (sim.images["station_id"] == x), "station_id"] = y
    reg = register_coded(prepare_views(sim.observations, images, RIG, 0.05), RIG, PARAMS)
    assert reg.first_station not in (a, b)
    assert set(reg.pairing_suspects) == {a, b}
    # Their coded targets reproject thousands of pixels off where the others fit to < 0.1 px.
    assert min(reg.pairing_suspects.values()) > 100 * max(first.rig_fit_rms_px, 0.01)
    hint = reg.pairing_hint or ""
    assert "pairing of main and assistant images may be wrong" in hint
    for s in (a, b):
        assert f"{s} ({reg.pairing_suspects[s]:.1f} px)" in hint
    assert "calibration" not in hint


def test_one_misread_code_is_not_called_a_pairing_problem(sim: Sim) -> None:
    obs = sim.observations.copy()
    st = sim.images.set_index("image_id")["station_id"]
    cam = sim.images.set_index("image_id")["camera"]
    coded = obs["code_id"].notna().to_numpy()
    rows = np.flatnonzero(
        coded
        & (obs["image_id"].map(st) == 10).to_numpy()
        & (obs["image_id"].map(cam) == "main").to_numpy()
    )
    obs.loc[rows[:2], "code_id"] = obs.loc[rows[:2], "code_id"].to_numpy()[::-1]  # two swapped
    reg = register_coded(prepare_views(obs, sim.images, RIG, 0.05), RIG, PARAMS)
    assert not reg.pairing_suspects and reg.pairing_hint is None


def test_a_self_calibrations_rough_rig_is_judged_against_the_stations_median(sim: Sim) -> None:
    """Issue 18: a self-calibration's first rig (nominal focal length, no distortion) fits every
    station to tenths of a pixel; real extraction's sigma_px (0.01 px) puts the limit at its
    0.5 px floor, so that all but a lucky few stations "do not fit". As a first estimate it is
    judged against the stations' own median fit; a calibration still meets the fixed limit."""
    from ivmp_core.errors import InputError

    cams = {}
    for name, f in (("main", 1.001), ("assistant", 0.9993)):
        c = RIG.intrinsics(name)
        dist = list(c.dist)
        dist[0] += 0.003
        cams[name] = c.model_copy(
            update={"fx_px": c.fx_px * f, "fy_px": c.fy_px * f, "dist": tuple(dist)}
        )
    rough = RIG.model_copy(update=cams)
    views = prepare_views(sim.observations.assign(sigma_px=0.01), sim.images, rough, 0.05)
    with pytest.raises(InputError, match="is the calibration from these cameras"):
        register_coded(views, rough, PARAMS)
    reg = register_coded(views, rough, PARAMS, rough_rig=True)
    assert 0.5 < reg.rig_fit_rms_px < 2.0
    assert set(reg.reasons) == {4, 5} and not reg.pairing_suspects and reg.pairing_hint is None
    centre_mm, rot_deg, _ = pose_errors(_poses_table(views, reg), sim)
    assert centre_mm.max() < 50.0 and rot_deg.max() < 0.6  # rough: the adjustment refines them


def test_an_image_that_does_not_fit_its_station_is_named(sim: Sim) -> None:
    """Issue 18 (the real panel: four assistant frames): one camera of a station
    exposed a moment later, its targets 15 px off; the station stands on the other camera's,
    and the image is named instead of its observations vanishing silently."""
    by = sim.images.set_index("image_id")
    obs = sim.observations.copy()
    station = obs["image_id"].map(by["station_id"]).to_numpy()
    camera = obs["image_id"].map(by["camera"]).to_numpy()
    late = (station == 10) & (camera == "assistant")
    obs.loc[late, "u_px"] += 15.0
    coded_late = np.flatnonzero(late & obs["code_id"].notna().to_numpy())
    obs = obs.drop(index=coded_late[::2]).reset_index(drop=True)  # the main camera dominates
    views = prepare_views(obs, sim.images, RIG, 0.05)
    reg = register_coded(views, RIG, PARAMS)
    assert 10 in reg.poses
    off = images_off_rig(views, reg)
    name = by.index[(by["station_id"] == 10) & (by["camera"] == "assistant")][0]
    assert list(off) == [name] and "do not fit station 10's pose" in off[name]
    clean = prepare_views(sim.observations, sim.images, RIG, 0.05)
    assert not images_off_rig(clean, register_coded(clean, RIG, PARAMS))
