"""Rig calibration on synthetic truth: a known rig sees a known board through cv2.projectPoints.

Board detections are built directly from projected corners plus Gaussian noise, so these tests
check the calibration (mono + stereo + uncertainties + pair screening), not the detectors
(see test_calibration_board.py for those).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from known_rig import D_ASSI, D_MAIN, K_ASSI, K_MAIN, R_RIG, SIZE, T_RIG

from ivmp_core.calibration.binocular import (
    CalibrationParams,
    RigCalibration,
    calibrate_rig,
    calibrate_rig_from_views,
)
from ivmp_core.calibration.board import Board, BoardNotFound, BoardView
from ivmp_core.errors import InputError

BOARD = Board(kind="chessboard", cols=9, rows=6, spacing_mm=30.0)


def _ij(board: Board) -> np.ndarray:
    jj, ii = np.divmod(np.arange(board.cols * board.rows), board.cols)
    return np.column_stack([ii, jj]).astype(np.int64)


def rig_views(
    seed: int, n_views: int = 12, noise_px: float = 0.1, board: Board = BOARD
) -> tuple[list[BoardView], list[BoardView]]:
    """Board views of the known rig: random board poses 0.5-0.8 m away (the board covers a
    third to half of the frame), tilted up to 40 deg, wholly inside both images; image noise
    N(0, noise_px) per coordinate."""
    rng = np.random.default_rng(seed)
    ij = _ij(board)
    obj = np.column_stack([ij * board.spacing_mm, np.zeros(len(ij))])
    centre = obj.mean(axis=0)
    main: list[BoardView] = []
    assi: list[BoardView] = []
    while len(main) < n_views:
        tilt = np.radians(rng.uniform([-40, -40, -20], [40, 40, 20]))
        r_b = cv2.Rodrigues(tilt)[0]
        target = np.array([rng.uniform(20, 180), rng.uniform(-60, 60), rng.uniform(500, 800)])
        t_b = target - r_b @ centre
        uv = []
        for k, d, r, t in (
            (K_MAIN, D_MAIN, r_b, t_b),
            (K_ASSI, D_ASSI, R_RIG @ r_b, R_RIG @ t_b + T_RIG),
        ):
            p, _ = cv2.projectPoints(obj, cv2.Rodrigues(r)[0], t, k, d)
            uv.append(p.reshape(-1, 2) + rng.normal(0, noise_px, (len(obj), 2)))
        inside = all(
            (p.min() > 20) and (p[:, 0].max() < SIZE[0] - 20) and (p[:, 1].max() < SIZE[1] - 20)
            for p in uv
        )
        if inside:
            main.append(BoardView(ij, uv[0], "synthetic"))
            assi.append(BoardView(ij, uv[1], "synthetic"))
    return main, assi


def _rot_sigma_deg(res: RigCalibration) -> float:
    return float(np.degrees(np.linalg.norm(res.rotation_vector_std_rad)))


def _angle_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r1 @ r2.T) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("joint", [True, False])
def test_recovers_known_rig(joint: bool) -> None:
    main, assi = rig_views(seed=1)
    res = calibrate_rig_from_views(
        main, assi, BOARD, SIZE, SIZE, params=CalibrationParams(joint_refinement=joint)
    )
    for cam, k_true, d_true in ((res.main, K_MAIN, D_MAIN), (res.assistant, K_ASSI, D_ASSI)):
        k = cam.camera_matrix
        assert abs(k[0, 0] / k_true[0, 0] - 1) < 1e-3
        assert abs(k[1, 1] / k_true[1, 1] - 1) < 1e-3
        # The principal point is the weakest intrinsic (sigma ~ 1.3 px here with k3 free).
        assert np.allclose(k[:2, 2], k_true[:2, 2], atol=4.0)
        assert np.allclose(cam.dist[:4], d_true[:4], atol=0.1)
        # Reported uncertainty covers the actual error (5 sigma) and is not absurdly large.
        errs = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]]) - k_true[[0, 1, 0, 1], [0, 1, 2, 2]]
        assert np.all(np.abs(errs) < 5 * cam.std[:4])
        assert np.all(cam.std[:4] < 2.0)
    assert _angle_deg(res.rotation, R_RIG) < max(0.02, 5 * _rot_sigma_deg(res))
    assert np.allclose(res.t_mm, T_RIG, atol=1.5)
    assert np.all(np.abs(res.t_mm - T_RIG) < 5 * res.t_mm_std)
    assert res.baseline_mm == pytest.approx(np.linalg.norm(T_RIG), abs=0.5)
    # OpenCV's RMS is per point over both coordinates: ~ sqrt(2) x 0.1 px noise.
    assert 0.08 < res.rms_px < 0.2
    assert res.epipolar_rms_px < 0.2
    assert res.refinement == ("joint" if joint else "fix_intrinsic")
    assert len(res.pairs) == 12 and not res.rejected


def test_reported_sigmas_match_monte_carlo_scatter() -> None:
    """Over independent noise draws, error / reported sigma has an RMS near 1 (joint mode;
    30 draws gave 0.8-1.2 per parameter)."""
    r_true = cv2.Rodrigues(R_RIG)[0].ravel()
    z = []
    for seed in range(12):
        main, assi = rig_views(seed=100 + seed, n_views=8, noise_px=0.3)
        res = calibrate_rig_from_views(main, assi, BOARD, SIZE, SIZE)
        k = res.main.camera_matrix
        z.append(
            [
                (k[0, 0] - K_MAIN[0, 0]) / res.main.std[0],
                (k[0, 2] - K_MAIN[0, 2]) / res.main.std[2],
                (res.assistant.camera_matrix[1, 1] - K_ASSI[1, 1]) / res.assistant.std[1],
                *((res.t_mm - T_RIG) / res.t_mm_std),
                *((cv2.Rodrigues(res.rotation)[0].ravel() - r_true) / res.rotation_vector_std_rad),
            ]
        )
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all(rms > 0.5) and np.all(rms < 1.7), rms
    assert 0.7 < np.sqrt(np.mean(np.square(z))) < 1.4


def test_pair_with_flipped_point_order_is_rejected() -> None:
    main, assi = rig_views(seed=2)
    bad = assi[4]
    flipped = np.column_stack(
        [BOARD.cols - 1 - bad.board_ij[:, 0], BOARD.rows - 1 - bad.board_ij[:, 1]]
    )
    assi[4] = BoardView(flipped, bad.image_px, "synthetic")
    names = [f"p{k}" for k in range(len(main))]
    res = calibrate_rig_from_views(main, assi, BOARD, SIZE, SIZE, names=names)
    assert [p for p, _ in res.rejected] == ["p4"]
    assert "relative pose" in res.rejected[0][1]
    assert "p4" not in res.pairs
    assert _angle_deg(res.rotation, R_RIG) < 5 * _rot_sigma_deg(res)
    assert np.all(np.abs(res.t_mm - T_RIG) < 5 * res.t_mm_std)


def test_board_missing_in_one_camera_rejects_the_pair_but_helps_the_other() -> None:
    main, assi = rig_views(seed=3, n_views=6)
    views_m: list[BoardView | BoardNotFound] = list(main)
    views_m[2] = BoardNotFound("no chessboard found")
    res = calibrate_rig_from_views(views_m, assi, BOARD, SIZE, SIZE)
    assert len(res.pairs) == 5
    assert res.rejected == (("pair002", "main: no chessboard found"),)
    assert len(res.assistant.views) == 6 and len(res.main.views) == 5


def test_partial_views_use_the_points_both_cameras_saw() -> None:
    main, assi = rig_views(seed=4, n_views=8)
    rng = np.random.default_rng(0)
    for k, v in enumerate(assi):
        keep = np.sort(rng.choice(len(v.board_ij), size=40, replace=False))
        assi[k] = BoardView(v.board_ij[keep], v.image_px[keep], "synthetic")
    res = calibrate_rig_from_views(main, assi, BOARD, SIZE, SIZE)
    assert _angle_deg(res.rotation, R_RIG) < 5 * _rot_sigma_deg(res)
    assert np.all(np.abs(res.t_mm - T_RIG) < 5 * res.t_mm_std)
    assert res.per_pair_rms_px.shape == (8, 2)


def test_to_dict_is_plain_json_with_the_contract_keys() -> None:
    main, assi = rig_views(seed=5, n_views=5)
    out = calibrate_rig_from_views(main, assi, BOARD, SIZE, SIZE).to_dict()
    json.dumps(out, allow_nan=False)
    for cam in ("main", "assistant"):
        assert set(out[cam]) >= {"fx", "fy", "cx", "cy", "dist", "std", "mono"}
        assert len(out[cam]["dist"]) == 5
    x = out["assistant_from_main"]
    assert np.asarray(x["R"]).shape == (3, 3) and len(x["t_mm"]) == 3
    assert out["baseline_mm"] == pytest.approx(np.linalg.norm(x["t_mm"]))
    assert out["rms_px"] > 0 and out["pairs_used"] == 5
    assert "(0, 0)" in out["pixel_convention"]


def test_too_few_pairs_is_one_line_input_error() -> None:
    main, assi = rig_views(seed=6, n_views=4)
    views_a: list[BoardView | BoardNotFound] = list(assi)
    views_a[0] = views_a[1] = BoardNotFound("no chessboard found")
    with pytest.raises(InputError, match="only 2 assistant") as exc:
        calibrate_rig_from_views(main, views_a, BOARD, SIZE, SIZE)
    assert "\n" not in str(exc.value) and "pair000" in str(exc.value)


def test_image_level_input_errors() -> None:
    grey = np.zeros((48, 64), np.uint8)
    with pytest.raises(InputError, match="3 main images but 2 assistant"):
        calibrate_rig([grey] * 3, [grey] * 2, BOARD)
    with pytest.raises(InputError, match="different sizes"):
        calibrate_rig([grey, grey, np.zeros((50, 64), np.uint8)], [grey] * 3, BOARD)
    with pytest.raises(InputError, match="board found in only 0"):
        calibrate_rig([grey] * 3, [grey] * 3, BOARD)


def test_centring_floor_adds_in_quadrature_to_the_residual_sigma() -> None:
    """The stated systematic centring term scales the covariance by (s^2 + f^2) / s^2 and
    nothing else: same solution, same residual sigma, both recorded in the JSON."""
    main, assi = rig_views(seed=7, n_views=8, noise_px=0.004)
    bare = calibrate_rig_from_views(
        main, assi, BOARD, SIZE, SIZE, params=CalibrationParams(centring_floor_px=0.0)
    )
    floored = calibrate_rig_from_views(
        main, assi, BOARD, SIZE, SIZE, params=CalibrationParams(centring_floor_px=0.003)
    )
    s = bare.residual_sigma_px
    assert 0.003 < s < 0.005  # the noise drawn, per coordinate
    assert floored.residual_sigma_px == pytest.approx(s)
    assert np.allclose(floored.main.camera_matrix, bare.main.camera_matrix)
    assert bare.covariance is not None and floored.covariance is not None
    factor = (s**2 + 0.003**2) / s**2
    assert np.allclose(floored.covariance, factor * bare.covariance, rtol=1e-9, atol=0)
    assert np.allclose(floored.main.std, np.sqrt(factor) * bare.main.std, rtol=1e-9)
    cov = floored.to_dict()["covariance"]
    assert cov["centring_floor_px"] == 0.003
    assert cov["residual_sigma_px"] == pytest.approx(s)
    # The default is the stated floor; it is negligible beside ordinary residuals (0.1 px).
    assert CalibrationParams().centring_floor_px == 0.0025
    loud = calibrate_rig_from_views(*rig_views(seed=7, n_views=8), BOARD, SIZE, SIZE)
    assert loud.residual_sigma_px > 0.08
