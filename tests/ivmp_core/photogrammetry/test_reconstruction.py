"""The initial reconstruction end to end on simulated observations, scored against truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pycolmap
import pytest
from recon_sim import (
    Sim,
    correspondence_errors,
    degraded,
    pose_errors,
    similarity,
    simulate,
)

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CameraIntrinsics, default_rig
from ivmp_core.photogrammetry.colmap_rig import from_colmap_pixels
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.reconstruction import InitialReconstruction, reconstruct

CALIBRATED = default_rig("full")  # what the user's calibration says
PARAMS = ReconstructParams()


def _run(sim: Sim) -> InitialReconstruction:
    return reconstruct(sim.observations, sim.images, CALIBRATED, PARAMS)


@pytest.fixture(scope="module")
def default_case() -> tuple[Sim, InitialReconstruction]:
    sim = simulate("default", noise_px=0.05, seed=3)
    return sim, _run(sim)


def _point_errors(out: InitialReconstruction, sim: Sim) -> np.ndarray:
    """Per-point distance (mm) to truth after the best similarity alignment."""
    truth_of = dict(
        zip(out.tracks["target_id"], sim.truth_label[out.tracks["obs_index"]], strict=True)
    )
    centre = {
        (str(c) if c > 0 else f"t{t}"): x
        for t, c, x in zip(sim.scene.target_id, sim.scene.code_id, sim.scene.centre_mm, strict=True)
    }
    est = out.points[["x_mm", "y_mm", "z_mm"]].to_numpy()
    true = np.array([centre[truth_of[t]] for t in out.points["target_id"]])
    s, r, t = similarity(est, true)
    return np.linalg.norm(est @ (s * r).T + t - true, axis=1)


def _check_complete_and_correct(out: InitialReconstruction, sim: Sim) -> None:
    assert out.poses["registered"].all(), out.poses[~out.poses["registered"]]
    assert (out.poses["reason"].isna()).all()
    assert correspondence_errors(out.tracks, sim) == {
        "wrong_code": 0,
        "mixed_tracks": 0,
        "split_targets": 0,
        "missing_targets": 0,
    }
    assert len(out.points) == len(sim.scene.target_id)
    centre_mm, rot_deg, scale = pose_errors(out.poses, sim)
    # The observations carry the targets' perspective eccentricity (up to ~0.08 px), which
    # registration does not model (the adjustment corrects it): 2.2 mm on the weakest station.
    assert centre_mm.max() < 3.0 and rot_deg.max() < 0.06
    assert abs(scale - 1.0) < 1e-3  # metric through the calibrated baseline
    err = _point_errors(out, sim)
    assert np.sqrt(np.mean(err**2)) < 0.4 and err.max() < 1.0


def test_default_scene_registers_every_station_and_reconstructs_every_target(
    default_case: tuple[Sim, InitialReconstruction],
) -> None:
    sim, out = default_case
    _check_complete_and_correct(out, sim)
    assert len(out.poses) == 24 and len(out.points) == 195
    # Every observation found its target; how each was found is recorded.
    assert len(out.tracks) == len(sim.observations) and len(out.match_log) == 0
    assert set(out.tracks["how"]) == {"code", "epipolar", "projection"}
    coded = sim.observations["code_id"].notna().to_numpy()[out.tracks["obs_index"]]
    assert (out.tracks["how"][coded] == "code").all()
    assert set(out.poses["method"]) == {"stereo", "coded", "coded+guided"}
    # Coded targets keep their code; uncoded labels are u0001.. without gaps.
    unc = sorted(t for t in out.points["target_id"] if t.startswith("u"))
    assert unc == [f"u{k:04d}" for k in range(1, len(unc) + 1)]
    assert set(out.points.loc[out.points["coded"], "target_id"]) == {
        str(c) for c in sim.scene.code_id if c > 0
    }
    n_obs = out.tracks.groupby("target_id").size()
    assert (out.points.set_index("target_id")["n_obs"] == n_obs[out.points["target_id"]]).all()
    assert out.tracks["residual_px"].max() < out.summary["projection_tolerance_px"]


def test_same_input_same_result_and_labels_follow_the_panel(
    default_case: tuple[Sim, InitialReconstruction],
) -> None:
    sim, out = default_case
    again = _run(sim)
    for name in ("poses", "tracks", "points", "match_log"):
        pd.testing.assert_frame_equal(getattr(out, name), getattr(again, name))
    # Labels run along the panel (x of the truth), first station to last.
    truth_of = dict(
        zip(out.tracks["target_id"], sim.truth_label[out.tracks["obs_index"]], strict=True)
    )
    x_of = {f"t{t}": x[0] for t, x in zip(sim.scene.target_id, sim.scene.centre_mm, strict=True)}
    unc = out.points[~out.points["coded"]].sort_values("target_id")
    x = np.array([x_of[truth_of[t]] for t in unc["target_id"]])
    assert np.corrcoef(np.arange(len(x)), x)[0, 1] > 0.99


def test_slightly_wrong_calibration_still_matches_everything() -> None:
    sim = simulate("default", noise_px=0.015, seed=4, perturb=True)
    out = _run(sim)
    _check_complete_and_correct(out, sim)
    # The calibration error shows in the coded pairs and widens the epipolar tolerance.
    assert out.summary["epipolar_tolerance_px"] > 1.5


@pytest.mark.parametrize(("scene", "perturb"), [("folded_panels", False), ("small_dent", True)])
def test_other_scenes(scene: str, perturb: bool) -> None:
    sim = simulate(scene, noise_px=0.03, seed=6, perturb=perturb)
    _check_complete_and_correct(_run(sim), sim)


@pytest.mark.parametrize(
    ("noise_px", "seed", "perturb", "rng_seed", "missing", "n"),
    [
        (0.03, 8, False, 0, 0.08, 12),
        # A spurious blob 1.8 px from a missing target's projection, within the tolerance
        # that the calibration error needs: caught only by its neighbours' residuals.
        (0.05, 12, True, 12, 0.10, 20),
    ],
)
def test_missing_extra_and_doubled_detections_make_no_wrong_match(
    noise_px: float, seed: int, perturb: bool, rng_seed: int, missing: float, n: int
) -> None:
    """Extraction misses targets, finds spurious blobs and splits a few (donuts)."""
    sim = simulate("default", noise_px=noise_px, seed=seed, perturb=perturb)
    base, base_labels, rng = degraded(sim, rng_seed, missing, n)
    uncoded = np.flatnonzero(base_labels.astype(str) != "None")
    uncoded = uncoded[base["code_id"].isna().to_numpy()[uncoded]]
    twin = rng.choice(uncoded, 10, replace=False)
    doubled = base.iloc[twin].assign(u_px=lambda d: d["u_px"] + 0.4)
    noisy = pd.concat([base, doubled], ignore_index=True)
    labels = np.concatenate([base_labels, base_labels[twin]])
    out = reconstruct(noisy, sim.images, CALIBRATED, PARAMS)
    assert out.poses["registered"].all()
    t = out.tracks.assign(truth=labels[out.tracks["obs_index"]])
    assert t["truth"].notna().all(), "a spurious detection joined a track"
    assert (
        t[~t["target_id"].str.startswith("u")]["target_id"]
        == t[~t["target_id"].str.startswith("u")]["truth"]
    ).all()
    assert (
        t[t["target_id"].str.startswith("u")].groupby("target_id")["truth"].nunique() == 1
    ).all()
    assert (t.groupby("truth")["target_id"].nunique() == 1).all()
    assert t["truth"].nunique() == len(sim.scene.target_id)
    # Each doubled detection: neither twin is guessed; both are logged as ambiguous.
    twins = np.concatenate([twin, len(base) + np.arange(len(twin))])
    logged = out.match_log.set_index("obs_index")["reason"]
    assert all(r in logged.index and logged[r].startswith(("ambiguous", "conflict")) for r in twins)
    assert not np.isin(twins, out.tracks["obs_index"]).any()
    # Every spurious row is accounted for in the log, with a reason.
    spurious = np.flatnonzero(base_labels.astype(str) == "None")
    assert len(spurious) == 48 * n and np.isin(spurious, out.match_log["obs_index"]).all()


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["default", "folded_panels", "small_dent"])
def test_poor_extraction_sweep_makes_no_wrong_correspondence(scene: str) -> None:
    """Six seeds per scene, half with a perturbed calibration: 10 % of the detections lost,
    20 spurious blobs per image. Stations may go unregistered (their reason says why);
    correspondences must never be wrong and no registered target may be lost."""
    for seed in range(10, 16):
        sim = simulate(scene, noise_px=0.05, seed=seed, perturb=seed % 2 == 0)
        rows, labels, _ = degraded(sim, seed, 0.10, 20)
        out = reconstruct(rows, sim.images, CALIBRATED, PARAMS)
        assert out.poses["reason"][~out.poses["registered"]].notna().all()
        assert out.poses["registered"].sum() >= len(out.poses) - 1
        t = out.tracks.assign(truth=labels[out.tracks["obs_index"]])
        assert t["truth"].notna().all(), (scene, seed)
        coded = ~t["target_id"].str.startswith("u")
        assert (t["target_id"][coded] == t["truth"][coded]).all(), (scene, seed)
        assert (t[~coded].groupby("target_id")["truth"].nunique() == 1).all(), (scene, seed)
        assert (t.groupby("truth")["target_id"].nunique() == 1).all(), (scene, seed)
        assert t["truth"].nunique() == len(sim.scene.target_id), (scene, seed)


def test_misread_codes_are_rejected_and_logged() -> None:
    sim = simulate("default", noise_px=0.03, seed=9)
    obs = sim.observations.copy()
    coded = np.flatnonzero(obs["code_id"].notna().to_numpy())
    wrong = coded[[5, 60, 200, 400, 700]]
    codes = sorted(int(c) for c in obs["code_id"].dropna().unique())
    obs.loc[wrong, "code_id"] = [
        codes[(codes.index(int(obs.loc[r, "code_id"])) + 7) % len(codes)] for r in wrong
    ]
    # And one coded target detected twice in one image (0.3 px apart).
    doubled = int(coded[100])
    obs = pd.concat([obs, obs.iloc[[doubled]].assign(u_px=lambda d: d["u_px"] + 0.3)])
    out = reconstruct(obs.reset_index(drop=True), sim.images, CALIBRATED, PARAMS)
    assert out.poses["registered"].all()
    errors = correspondence_errors(out.tracks, sim)
    assert errors["wrong_code"] == 0 and errors["missing_targets"] == 0
    logged = out.match_log.set_index("obs_index")["reason"]
    why = ("coded observation inconsistent", "code read twice")
    assert all(logged[r].startswith(why) for r in wrong)
    assert logged[doubled] == logged[len(obs) - 1] == "code read twice in this image"
    assert not np.isin(np.append(wrong, [doubled, len(obs) - 1]), out.tracks["obs_index"]).any()


def test_model_is_a_colmap_reconstruction_that_round_trips(
    default_case: tuple[Sim, InitialReconstruction], tmp_path
) -> None:
    sim, out = default_case
    rec = out.model
    assert (rec.num_rigs(), rec.num_cameras(), rec.num_frames()) == (1, 2, 24)
    assert rec.num_reg_images() == 48 and rec.num_points3D() == len(out.points)
    (tmp_path / "bin").mkdir()
    (tmp_path / "txt").mkdir()
    rec.write(tmp_path / "bin")
    rec.write_text(tmp_path / "txt")
    for back in (
        pycolmap.Reconstruction(tmp_path / "bin"),
        pycolmap.Reconstruction(tmp_path / "txt"),
    ):
        assert back.num_frames() == 24 and back.num_points3D() == len(out.points)
        # A point projects where its observation is, to within the initial residual.
        pid = 1
        p = back.point3D(pid)
        xyz = out.points.iloc[pid - 1][["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
        np.testing.assert_allclose(p.xyz, xyz, atol=1e-9)
        for el in p.track.elements:
            img = back.image(el.image_id)
            uv = back.camera(img.camera_id).img_from_cam(img.cam_from_world() * p.xyz[None])
            name = img.name
            row = out.tracks[
                (out.tracks["image_id"] == name)
                & (out.tracks["target_id"] == out.points.iloc[pid - 1]["target_id"])
            ].iloc[0]
            obs_uv = sim.observations.iloc[int(row["obs_index"])][["u_px", "v_px"]].to_numpy(
                dtype=float
            )
            assert np.linalg.norm(from_colmap_pixels(uv)[0] - obs_uv) == pytest.approx(
                row["residual_px"], abs=1e-6
            )


def _subset(sim: Sim, stations: list[int]) -> tuple[pd.DataFrame, pd.DataFrame]:
    st = sim.images.set_index("image_id")["station_id"]
    sel = sim.observations["image_id"].map(st).isin(stations).to_numpy()
    return sim.observations[sel].reset_index(drop=True), sim.images[
        sim.images["station_id"].isin(stations)
    ]


def test_disconnected_stations_are_reported_not_dropped(
    default_case: tuple[Sim, InitialReconstruction],
) -> None:
    sim, _ = default_case
    obs, imgs = _subset(sim, [0, 1, 2, 3, 18, 19])
    out = reconstruct(obs, imgs, CALIBRATED, PARAMS)
    p = out.poses.set_index("station_id")
    assert p.loc[[0, 1, 2, 3], "registered"].all()
    assert not p.loc[[18, 19], "registered"].any()
    assert all("shares no coded targets" in r for r in p.loc[[18, 19], "reason"])
    assert (out.match_log["reason"] == "image of a station that is not registered").sum() == int(
        obs["image_id"].str.startswith(("s018", "s019")).sum()
    )
    with pytest.raises(InputError, match="only 1 station could be registered"):
        reconstruct(*_subset(sim, [0, 18]), CALIBRATED, PARAMS)


def test_bad_input_is_one_line_errors(default_case: tuple[Sim, InitialReconstruction]) -> None:
    sim, _ = default_case
    obs, imgs = sim.observations, sim.images
    with pytest.raises(InputError, match="no observations"):
        reconstruct(obs.iloc[:0], imgs, CALIBRATED, PARAMS)
    with pytest.raises(InputError, match="no coded targets"):
        reconstruct(
            obs.assign(code_id=pd.array([pd.NA] * len(obs), dtype="Int64")),
            imgs,
            CALIBRATED,
            PARAMS,
        )
    with pytest.raises(InputError, match="lacks"):
        reconstruct(obs, imgs[imgs["image_id"] != "s003_main"], CALIBRATED, PARAMS)
    # A calibration of another camera: other image size ...
    with pytest.raises(
        InputError, match="rig does not fit the images: image s000_main is 6576 x 4384 px"
    ):
        reconstruct(obs, imgs, default_rig("half"), PARAMS)
    # ... or the same size but another lens.
    other = CALIBRATED.model_copy(update={"main": CameraIntrinsics(fx_px=3900.0, fy_px=3900.0)})
    with pytest.raises(InputError, match="the rig does not fit the images: station .* RMS"):
        reconstruct(obs, imgs, other, PARAMS)
    with pytest.raises(InputError, match="only 1 station"):
        reconstruct(*_subset(sim, [0]), CALIBRATED, PARAMS)
    with pytest.raises(ValueError):
        ReconstructParams(projection_min_tolerance_px=10.0, max_tolerance_px=5.0)
    with pytest.raises(ValueError):
        ReconstructParams(extra_key=1)  # type: ignore[call-arg]
