"""Rig-constrained adjustment on observation-level networks with known truth (seeded)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from adjust_sim import Case, errors, initial, make_case, noisy

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, CameraIntrinsics
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.bundle_adjustment import AdjustResult, adjust
from ivmp_core.photogrammetry.colmap_model import pose_matrix

NOISE_PX = 0.015  # extraction's full-resolution RMSE


@pytest.fixture(scope="module")
def case() -> Case:
    return make_case()


def _run(case: Case, obs: pd.DataFrame | None = None, **kw: object) -> AdjustResult:
    poses, pts = initial(case, seed=1)
    obs = noisy(case, 2, NOISE_PX) if obs is None else obs
    p = AdjustParams(**kw)  # type: ignore[arg-type]
    return adjust(obs, case.images, case.rig, poses, case.tracks, pts, case.bars, p)


def _qa(r: AdjustResult) -> dict[str, bool]:
    return dict(zip(r.qa["gate"], r.qa["passed"], strict=True))


def test_calibrated_rig_adjustment_accuracy_and_gates(case: Case) -> None:
    r = _run(case)
    panel = case.truth_points[case.truth_points["kind"] == "panel"]
    assert sorted(r.points3d["target_id"]) == sorted(panel["target_id"])  # bar ends excluded
    rmse = np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0))
    # ~12 rays of 0.015 px at 2.5 m: ~0.004 mm per axis; the bar is 0.006 mm.
    assert (rmse < 0.0065).all(), rmse
    sig = np.sqrt((r.points3d[["sx_mm", "sy_mm", "sz_mm"]] ** 2).mean().to_numpy())
    assert np.all((sig / rmse > 0.7) & (sig / rmse < 1.4)), (sig, rmse)
    assert r.summary["sigma0"] == pytest.approx(1.0, abs=0.1)
    assert r.rejected.empty
    assert all(_qa(r).values()), r.qa
    assert r.scale_bars["passed"].all()
    assert (r.scale_bars["residual_mm"].abs() < 0.015).all()
    assert r.covariance_mm2.shape == (3 * len(r.points3d),) * 2
    np.testing.assert_allclose(np.sqrt(np.diag(r.covariance_mm2))[0::3], r.points3d["sx_mm"])
    assert r.residuals["used"].all() and len(r.residuals) == len(case.tracks)
    # Datum: origin at the panel centroid, z normal to the panel's plane.
    xyz = r.points3d[["x_mm", "y_mm", "z_mm"]].to_numpy()
    np.testing.assert_allclose(xyz.mean(axis=0), 0.0, atol=1e-6)
    assert np.ptp(xyz[:, 0]) > np.ptp(xyz[:, 1]) > np.ptp(xyz[:, 2])


def test_gauge_frame_fixed_and_rig_tied(case: Case) -> None:
    r = _run(case)
    poses0, _ = initial(case, seed=1)
    fixed = r.summary["fixed_station"]
    a_from_w = np.asarray(r.summary["antenna_from_adjustment"])
    final = pose_matrix(
        r.poses.set_index("station_id").loc[fixed].to_dict() | {"station_id": fixed}
    )
    start = pose_matrix(poses0.set_index("station_id").loc[fixed].to_dict() | {"station_id": fixed})
    np.testing.assert_allclose(final @ a_from_w, start, atol=1e-9)
    np.testing.assert_allclose(r.rig.assistant_from_main, case.rig.assistant_from_main, atol=1e-12)
    assert r.rig == case.rig


def test_gross_errors_rejected_with_reasons_and_nothing_else(case: Case) -> None:
    obs = noisy(case, 2, NOISE_PX)
    bad = [17, 400, 733]
    obs.loc[bad, "u_px"] += [0.6, -1.5, 0.2]
    obs.loc[bad[1], "v_px"] += 3.0
    r = _run(case, obs)
    assert r.rejected["obs_index"].tolist() == bad
    assert (r.rejected["residual_px"] > 0.15).all()
    assert r.rejected["reason"].str.contains("robust sigma0").all()
    assert (r.rejected["iteration"] >= 1).all()
    assert r.rejected["target_id"].tolist() == case.tracks.loc[bad, "target_id"].tolist()
    assert (~r.residuals.set_index("obs_index").loc[bad, "used"]).all()
    rmse = np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0))
    assert (rmse < 0.0065).all()
    assert _qa(r)["rejected_fraction"]


def test_wrong_baseline_fails_bar_gate_and_refined_rig_takes_scale_from_bars(case: Case) -> None:
    # A calibration whose baseline is 0.1 % long: every length 1000 ppm too long.
    t = np.asarray(case.rig.t_mm) * 1.001
    wrong = case.rig.model_copy(update={"t_mm": tuple(float(v) for v in t)})
    poses, pts = initial(case, seed=1)
    obs = noisy(case, 2, NOISE_PX)
    r = adjust(obs, case.images, wrong, poses, case.tracks, pts, case.bars, AdjustParams())
    assert not r.scale_bars["passed"].any()
    assert (r.scale_bars["residual_mm"] > 0.5).all()  # ~ +1 mm on 1 m
    assert not _qa(r)["bar_1_residual_mm"]
    fixed = adjust(
        obs,
        case.images,
        wrong,
        poses,
        case.tracks,
        pts,
        case.bars,
        AdjustParams(refine_sensor_from_rig=True),
    )
    assert fixed.summary["scale_source"].startswith("scale bars")
    assert abs(fixed.summary["scale_factor"] - 1.0) > 5e-4  # the bars undid the baseline
    assert fixed.scale_bars["passed"].all()
    qa = _qa(fixed)
    assert qa["scale_from_bars_ppm"] and qa["rig_tie_mm"]
    tie = fixed.qa.set_index("gate").loc["rig_tie_mm", "value"]
    assert tie > 0.0  # the relative pose was free
    rmse = np.sqrt((errors(case, fixed.points3d) ** 2).mean(axis=0))
    assert (rmse < 0.01).all(), rmse
    sig = np.sqrt((fixed.points3d[["sx_mm", "sy_mm", "sz_mm"]] ** 2).mean().to_numpy())
    assert (sig > 0).all() and (sig < 0.02).all()


def test_self_calibration_of_focal_and_principal_point(case: Case) -> None:
    off = case.rig.main.model_copy(update={"fx_px": case.rig.main.fx_px + 1.0})
    rig = case.rig.model_copy(update={"main": off})
    poses, pts = initial(case, seed=1)
    p = AdjustParams(refine_focal_length=True, refine_principal_point=True)
    r = adjust(noisy(case, 2, NOISE_PX), case.images, rig, poses, case.tracks, pts, case.bars, p)
    assert r.summary["rig_used"] == "self-calibrated"
    assert abs(r.rig.main.fx_px - case.rig.main.fx_px) < 0.5  # pulled back towards truth
    assert r.summary["sigma0"] == pytest.approx(1.0, abs=0.15)
    assert np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0)).max() < 0.02


def test_self_calibration_far_from_its_start_stops_with_one_line(case: Case) -> None:
    # Issue 18 / seed 111 of the rendered self-calibrated demos: from a start 2x off (or into a
    # degenerate solution) the principal distance leaves 1.5x of its start: one line, no crash.
    half = {"fx_px": case.rig.main.fx_px / 2.0, "fy_px": case.rig.main.fy_px / 2.0}
    rig = case.rig.model_copy(
        update={
            "main": case.rig.main.model_copy(update=half),
            "assistant": case.rig.assistant.model_copy(
                update={
                    "fx_px": case.rig.assistant.fx_px / 2.0,
                    "fy_px": case.rig.assistant.fy_px / 2.0,
                }
            ),
        }
    )
    poses, pts = initial(case, seed=1)
    p = AdjustParams(refine_focal_length=True, refine_principal_point=True)
    with pytest.raises(InputError, match="self-calibration diverged: .* focal length"):
        adjust(noisy(case, 2, NOISE_PX), case.images, rig, poses, case.tracks, pts, case.bars, p)


def test_distortion_self_calibration_with_k3(case: Case) -> None:
    # A calibration with a wrong k1 and a (spurious) k3, as OpenCV estimates it.
    main = case.rig.main.model_copy(update={"dist": (-0.0448, 0.012, 2e-5, -1.5e-5, 1e-4)})
    rig = case.rig.model_copy(update={"main": main})
    poses, pts = initial(case, seed=1)
    p = AdjustParams(refine_distortion=True)
    r = adjust(noisy(case, 2, NOISE_PX), case.images, rig, poses, case.tracks, pts, case.bars, p)
    assert r.summary["sigma0"] == pytest.approx(1.0, abs=0.15)
    assert r.summary["rig_used"] == "self-calibrated"
    assert r.rig.main.dist != main.dist and r.rig.assistant.dist != case.rig.assistant.dist
    assert np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0)).max() < 0.02


def test_bar_end_seen_once_or_never_fails_gate_without_crash(case: Case) -> None:
    obs = noisy(case, 2, NOISE_PX)
    a, b = case.bars[0].target_id_a, case.bars[1].target_id_b
    keep_one = case.tracks.index[case.tracks["target_id"] == a][1:]
    never = case.tracks.index[case.tracks["target_id"] == b]
    tracks = case.tracks.drop(index=keep_one.union(never))
    poses, pts = initial(case, seed=1)
    r = adjust(obs, case.images, case.rig, poses, tracks, pts, case.bars, AdjustParams())
    assert r.scale_bars["passed"].tolist() == [False, False]
    assert "seen in 1 image" in r.scale_bars["detail"].iloc[0]
    assert "seen in 0 image" in r.scale_bars["detail"].iloc[1]
    assert not _qa(r)["bar_1_residual_mm"] and not _qa(r)["bar_2_residual_mm"]
    assert "fewer than 2" in r.rejected["reason"].iloc[0]  # the lone observation is logged
    assert len(r.points3d) == (case.truth_points["kind"] == "panel").sum()


def test_unregistered_station_recorded(case: Case) -> None:
    poses, pts = initial(case, seed=1)
    poses.loc[poses["station_id"] == 3, "registered"] = False
    r = adjust(
        noisy(case, 2, NOISE_PX),
        case.images,
        case.rig,
        poses,
        case.tracks,
        pts,
        case.bars,
        AdjustParams(),
    )
    qa = r.qa.set_index("gate")
    assert not qa.loc["unregistered_stations", "passed"]
    assert qa.loc["unregistered_stations", "detail"] == "3"
    assert 3 not in set(r.poses["station_id"])


def test_bad_input_is_one_line_error(case: Case) -> None:
    poses, pts = initial(case, seed=1)
    obs = noisy(case, 2, NOISE_PX)
    with pytest.raises(InputError, match="matched observations"):
        adjust(
            obs, case.images, case.rig, poses, case.tracks.iloc[:4], pts, case.bars, AdjustParams()
        )
    other = case.rig.model_copy(update={"main": CameraIntrinsics().binned(4)})
    with pytest.raises(InputError, match="another camera"):
        adjust(obs, case.images, other, poses, case.tracks, pts, case.bars, AdjustParams())
    with pytest.raises(InputError, match="no registered station"):
        adjust(
            obs,
            case.images,
            case.rig,
            poses.assign(registered=False),
            case.tracks,
            pts,
            case.bars,
            AdjustParams(),
        )


def test_calibration_of_another_camera_same_size_fails_sigma0_gate(case: Case) -> None:
    # Same sensor size, 2 % different focal length: the fit is poor and the gate says so.
    main = case.rig.main.model_copy(update={"fx_px": case.rig.main.fx_px * 1.02})
    poses, pts = initial(case, seed=1)
    r = adjust(
        noisy(case, 2, NOISE_PX),
        case.images,
        case.rig.model_copy(update={"main": main}),
        poses,
        case.tracks,
        pts,
        case.bars,
        AdjustParams(max_rejection_rounds=2),
    )
    assert not _qa(r)["sigma0"]
    assert r.summary["sigma0"] > 2.0
    assert not _qa(r)["rejected_fraction"]  # and the rejections pile up


def test_a_small_reject_k_is_bounded_and_fails_the_gate_instead_of_the_network(case: Case) -> None:
    # reject_k = 2 flags ~13 % of good observations per round (the Rayleigh tail beyond 2
    # sigma); unbounded, the rounds shed them until the network is undetermined.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no numpy warning on stderr
        r = _run(case, reject_k=2.0, max_rejection_rounds=10)
    n = len(case.tracks)
    assert len(r.rejected) <= int(0.1 * n)
    assert r.summary["rejection_bounded"].startswith("stopped in round ")
    assert not _qa(r)["rejected_fraction"]
    rmse = np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0))
    assert (rmse < 0.01).all()
    assert _run(case).summary["rejection_bounded"] is None


def test_self_calibration_from_zero_distortion_rejects_no_good_observation(case: Case) -> None:
    # Self-calibration starts from a pinhole (no distortion): the lens's true distortion moves
    # the image corners by pixels. Judged against that start, rejection shed the correct edge
    # observations; the distortion is fitted before each rejection round instead.
    rig = case.rig.model_copy(
        update={c: case.rig.intrinsics(c).model_copy(update={"dist": (0.0,) * 5}) for c in CAMERAS}
    )
    poses, pts = initial(case, seed=1)
    p = AdjustParams(
        refine_sensor_from_rig=True,
        refine_focal_length=True,
        refine_principal_point=True,
        refine_distortion=True,
        propagate_calibration=False,
    )
    obs = noisy(case, 2, NOISE_PX)  # no outlier in them
    r = adjust(obs, case.images, rig, poses, case.tracks, pts, case.bars, p)
    assert r.summary["n_rejected"] <= 0.005 * len(case.tracks), r.summary["n_rejected"]
    assert r.summary["sigma0"] == pytest.approx(1.0, abs=0.15)
    for cam in CAMERAS:
        true_k1 = case.rig.intrinsics(cam).dist[0]
        assert r.rig.intrinsics(cam).dist[0] == pytest.approx(true_k1, rel=0.05)
    # the bars are observations of the self-calibrating adjustment: no stretch of x against y
    assert r.summary["bars_observed_in_adjustment"] == 2
    assert r.scale_bars["detail"].str.contains("no independent check").all()
    assert r.scale_bars["residual_z"].isna().all()  # observed: no independent sigma
    assert np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0)).max() < 0.01


def _focus_breathing(case: Case, seed: int, rms_px: float) -> tuple[pd.DataFrame, dict]:
    """Noisy observations of images whose principal distance moves by its own offset each
    (N(0, rms_px) per image, both cameras): u - cx scales by (f + df) / f. Returns them and
    the offsets by (station, camera)."""
    obs = noisy(case, 2, NOISE_PX)
    rng = np.random.default_rng(seed)
    img = case.images.set_index("image_id")
    offsets = {k: rng.normal(0.0, rms_px) for k in img.index}
    df = obs["image_id"].map(offsets).to_numpy()
    cams = img.loc[obs["image_id"], "camera"].to_numpy()
    for cam in CAMERAS:
        on = cams == cam
        c = case.rig.intrinsics(cam)
        centre, f = np.array([c.cx_px, c.cy_px]), np.array([c.fx_px, c.fy_px])
        shift = df[on, None] * (case.truth_uv[on] - centre) / f
        obs.loc[on, ["u_px", "v_px"]] = obs.loc[on, ["u_px", "v_px"]].to_numpy() + shift
    return obs, offsets


def test_per_image_focal_length_models_focus_breathing(case: Case) -> None:
    obs, offsets = _focus_breathing(case, 5, 0.3)
    still, _ = _focus_breathing(case, 5, 0.0)
    poses, pts = initial(case, seed=1)
    kw = dict(refine_focal_length=True, refine_principal_point=True, refine_distortion=True)
    plain = AdjustParams(**kw)  # type: ignore[arg-type]
    per_image = AdjustParams(**kw, per_image_intrinsics=("f",))  # type: ignore[arg-type]
    args = (case.images, case.rig, poses, case.tracks, pts, case.bars)
    r_plain = adjust(obs, *args, plain)
    r = adjust(obs, *args, per_image)
    r_still = adjust(still, *args, per_image)
    # 0.3 px of breathing is 20 sigma at the image edge: one focal length per camera cannot
    # take it (poses absorb part, sigma0 2, points 0.12 mm off, sigmas 2-4x too small), one
    # per image does: sigma0 back to 1 and the same points as without any breathing.
    assert r_plain.summary["sigma0"] > 1.6, r_plain.summary["sigma0"]
    assert r.summary["sigma0"] == pytest.approx(1.0, abs=0.15)
    assert r.summary["n_rejected"] <= 0.005 * len(case.tracks)
    xyz = ["x_mm", "y_mm", "z_mm"]
    assert np.abs(r.points3d[xyz].to_numpy() - r_still.points3d[xyz].to_numpy()).max() < 1e-3
    rmse = np.sqrt((errors(case, r.points3d) ** 2).mean(axis=0))
    assert rmse.max() < 0.05, rmse
    # the offsets are unknowns of the covariance: the sigmas stay honest
    sig = np.sqrt((r.points3d[["sx_mm", "sy_mm", "sz_mm"]] ** 2).mean()).to_numpy()
    assert ((sig / rmse > 0.7) & (sig / rmse < 1.7)).all(), sig / rmse
    img = case.images.set_index("image_id")
    s = r.summary["per_image_intrinsics"]
    for cam in CAMERAS:
        true = np.array([v for k, v in offsets.items() if img.at[k, "camera"] == cam])
        true_rms = float(np.sqrt(np.mean((true - true.mean()) ** 2)))
        assert s[cam]["f"]["rms_px"] == pytest.approx(true_rms, rel=0.25)


def test_per_image_intrinsics_need_their_camera_value_free(case: Case) -> None:
    with pytest.raises(InputError, match="refine_focal_length"):
        _run(case, per_image_intrinsics=("f",))
    with pytest.raises(InputError, match="refine_principal_point"):
        _run(case, refine_focal_length=True, per_image_intrinsics=("cx",))


def test_bar_length_sigma_is_honest_over_noise_seeds(case: Case) -> None:
    # Each bar is an independent check of the calibrated rig's network: its residual over its
    # length's sigma (from the covariance) and the certificate's is ~N(0, 1) (issue 18).
    res, sig, z = [], [], []
    for seed in range(2, 10):
        r = _run(case, obs=noisy(case, seed, NOISE_PX))
        bars = r.scale_bars
        assert (bars["length_sigma_mm"] > 0.0005).all() and (bars["length_sigma_mm"] < 0.02).all()
        res += bars["residual_mm"].tolist()
        sig += bars["length_sigma_mm"].tolist()
        z += bars["residual_z"].tolist()
    assert 0.6 < float(np.sqrt(np.mean(np.square(z)))) < 1.6, z
    assert 0.6 < float(np.sqrt(np.mean(np.square(res))) / np.sqrt(np.mean(np.square(sig)))) < 1.6
