"""Joining one target's two tracks that matching left apart (issue 18, the real panel)."""

from __future__ import annotations

import numpy as np
from recon_sim import simulate

from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.photogrammetry.colmap_model import pose_matrix
from ivmp_core.photogrammetry.rays import cams_from_world, prepare_views
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.reconstruction import reconstruct
from ivmp_core.photogrammetry.track_merge import merge_split_tracks

RIG = default_rig("full")


def test_a_split_track_is_joined_and_two_targets_are_not() -> None:
    sim = simulate("default", noise_px=0.05, seed=3)
    r = reconstruct(sim.observations, sim.images, RIG, ReconstructParams())
    assert r.summary["n_split_tracks_joined"] == 0  # nothing is split on the simulated scene
    views = prepare_views(sim.observations, sim.images, RIG, 0.05)
    poses = {int(p.station_id): pose_matrix(p._asdict()) for p in r.poses.itertuples()}
    cfw = cams_from_world(views, RIG, poses)
    labels = r.points["target_id"].tolist()
    n_coded = int(r.points["coded"].sum())
    rows = r.tracks["obs_index"].to_numpy()
    target = np.array([labels.index(t) for t in r.tracks["target_id"]], dtype=np.int64)
    tol = r.summary["projection_tolerance_px"]
    # Split the best-seen uncoded target by station: two tracks, disjoint images, one target.
    n_obs = np.bincount(target, minlength=len(labels))
    t = n_coded + int(np.argmax(n_obs[n_coded:]))
    mine = target == t
    late = mine & (views.station[rows] > np.median(views.station[rows[mine]]))
    split = target.copy()
    split[late] = len(labels)
    joined, new_index, joins = merge_split_tracks(
        views, RIG, cfw, rows, split, n_coded, len(labels) + 1, tol, 40.0
    )
    assert joins == 1 and new_index[len(labels)] == new_index[t]
    np.testing.assert_array_equal(joined, target)  # exactly the original tracks back
    # Two real targets with disjoint images, however far the candidate search reaches, stay
    # apart: their rays do not meet.
    a, b = n_coded + np.argsort(n_obs[n_coded:])[-2:]
    two = target.copy()
    drop = ((two == a) & (views.station[rows] > 12)) | ((two == b) & (views.station[rows] <= 12))
    two[drop] = -1
    keep = two >= 0
    _, _, joins = merge_split_tracks(
        views, RIG, cfw, rows[keep], two[keep], n_coded, len(labels), tol, 5000.0
    )
    assert joins == 0
