"""Registration of stations with too few coded targets through the uncoded ones (issue 18)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from recon_sim import Sim, correspondence_errors, pose_errors, simulate

from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.geometry.kinematics import invert, rotation_from_rotvec, transform
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.reconstruction import reconstruct
from ivmp_core.photogrammetry.resection import cloud_poses

RIG = default_rig("full")


@pytest.fixture(scope="module")
def sim() -> Sim:
    return simulate("default", noise_px=0.05, seed=3)


def _weakened(sim: Sim) -> tuple[pd.DataFrame, np.ndarray]:
    """Station 10 keeps one code, station 12 none, station 14 three codes in its main image
    only (a hot spot, a hand); their uncoded targets stay. Returns rows and truth labels."""
    obs = sim.observations
    by = sim.images.set_index("image_id")
    station = obs["image_id"].map(by["station_id"]).to_numpy()
    camera = obs["image_id"].map(by["camera"]).to_numpy()
    coded = obs["code_id"].notna().to_numpy()
    drop = np.zeros(len(obs), dtype=bool)
    for s, keep, cams in ((10, 1, ("main", "assistant")), (12, 0, ()), (14, 3, ("main",))):
        rows = np.flatnonzero(coded & (station == s))
        kept = sorted(set(obs.loc[rows, "code_id"].tolist()))[:keep]
        ok = obs.loc[rows, "code_id"].isin(kept).to_numpy() & np.isin(camera[rows], cams)
        drop[rows[~ok]] = True
    return obs[~drop].reset_index(drop=True), sim.truth_label[~drop]


def test_weakly_coded_stations_register_through_the_uncoded_targets(sim: Sim) -> None:
    obs, labels = _weakened(sim)
    r = reconstruct(obs, sim.images, RIG, ReconstructParams())
    poses = r.poses.set_index("station_id")
    for s in (10, 14):
        assert poses.at[s, "registered"] and poses.at[s, "method"] == "resection"
        assert poses.at[s, "n_inliers"] >= 100  # coded + uncoded targets of both cameras
    # No code at all on a regular grid: a pose shifted by one grid pitch fits as many points.
    # That station is left out with its reason, never placed on the wrong targets.
    assert not poses.at[12, "registered"] and "resection ambiguous" in poses.at[12, "reason"]
    assert poses["registered"].sum() == 23
    centre_mm, rot_deg, _ = pose_errors(r.poses, sim)
    assert centre_mm.max() < 3.0 and rot_deg.max() < 0.06  # as the well coded stations
    errors = correspondence_errors(r.tracks, Sim(**{**sim.__dict__, "truth_label": labels}))
    assert errors == {"wrong_code": 0, "mixed_tracks": 0, "split_targets": 0, "missing_targets": 0}
    mine = r.tracks[
        r.tracks["image_id"].isin(sim.images.loc[sim.images.station_id == 14, "image_id"])
    ]
    assert len(mine) >= 100  # its uncoded targets are in the tracks


def test_cloud_poses_fit_stereo_points_without_correspondences() -> None:
    """A station's stereo points (some missing, ghosts among them) are placed on known points
    with no correspondence given; the true pose is the best supported candidate."""
    rng = np.random.default_rng(4)
    known = np.column_stack([rng.uniform(0, 700, 150), rng.uniform(0, 500, 150), np.zeros(150)])
    rig_from_world = transform(rotation_from_rotvec([2.9, 0.2, -0.3]), [-300.0, 250.0, 900.0])
    seen = known[rng.random(150) < 0.6]
    local = (seen @ rig_from_world[:3, :3].T + rig_from_world[:3, 3]) + rng.normal(
        0, 0.2, seen.shape
    )
    ghosts = rng.uniform([-400, -300, 600], [400, 300, 1200], (40, 3))
    got = cloud_poses(np.vstack([local, ghosts]), known, 2.0, seed=0)
    assert got
    d = invert(got[0])[:3, 3] - invert(rig_from_world)[:3, 3]
    err = got[0][:3, :3] @ rig_from_world[:3, :3].T
    assert np.linalg.norm(d) < 1.0
    assert np.degrees(np.arccos(np.clip((np.trace(err) - 1) / 2, -1, 1))) < 0.1
    # Points that fit nothing give no candidate worth verifying.
    assert not cloud_poses(rng.uniform(-1e4, -9e3, (30, 3)), known, 2.0, seed=0)
