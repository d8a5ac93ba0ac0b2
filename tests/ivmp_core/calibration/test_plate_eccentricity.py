"""Eccentricity correction in the rig calibration: a circle board whose measured centres are the
exact ellipse centres (not the projected dot centres) biases an uncorrected calibration; the
corrected one recovers the rig. The views are synthetic (exact conics), so this checks the
correction loop, not the detector (the rendered check is in bench/accuracy.py and the
calibrate stage's tests)."""

from __future__ import annotations

import cv2
import numpy as np
from known_rig import D_ASSI, D_MAIN, K_ASSI, K_MAIN, R_RIG, SIZE, T_RIG

from ivmp_core.calibration.binocular import CalibrationParams, calibrate_rig_from_views
from ivmp_core.calibration.board import Board, BoardView
from ivmp_core.calibration.plate_eccentricity import debias_views
from ivmp_core.targets.centre_bias import centre_bias_px, distorted_images_px

BOARD = Board(kind="circles", cols=9, rows=7, spacing_mm=30.0)
RADIUS_MM = 7.0


def _views(seed: int, n_views: int = 14) -> tuple[list[BoardView], list[BoardView]]:
    """Dot-board views whose image points are the distorted ellipse centres of 14 mm dots and
    whose semi-major axes are those of the distorted images (what an ellipse fit measures)."""
    rng = np.random.default_rng(seed)
    jj, ii = np.divmod(np.arange(BOARD.cols * BOARD.rows), BOARD.cols)
    ij = np.column_stack([ii, jj]).astype(np.int64)
    obj = np.column_stack([ij * BOARD.spacing_mm, np.zeros(len(ij))])
    main: list[BoardView] = []
    assi: list[BoardView] = []
    while len(main) < n_views:
        r_b = cv2.Rodrigues(np.radians(rng.uniform([-35, -35, -15], [35, 35, 15])))[0]
        aim = np.array([rng.uniform(20, 180), rng.uniform(-50, 50), rng.uniform(550, 800)])
        t_b = aim - r_b @ obj.mean(axis=0)
        out = []
        for k, d, r, t in (
            (K_MAIN, D_MAIN, r_b, t_b),
            (K_ASSI, D_ASSI, R_RIG @ r_b, R_RIG @ t_b + T_RIG),
        ):
            pts = obj @ r.T + t
            normals = np.tile(r[:, 2], (len(pts), 1))
            p, _ = cv2.projectPoints(obj, cv2.Rodrigues(r)[0], t, k, d)
            uv = p.reshape(-1, 2) + centre_bias_px(k, pts, normals, RADIUS_MM, d)
            semi = distorted_images_px(k, d, pts, normals, RADIUS_MM)[1][:, 0]
            out.append(BoardView(ij, uv, "synthetic", semi))
        if all(v.image_px.min() > 30 and (v.image_px < np.array(SIZE) - 30).all() for v in out):
            main.append(out[0])
            assi.append(out[1])
    return main, assi


def test_uncorrected_dots_bias_the_calibration_and_the_correction_removes_it() -> None:
    main, assi = _views(seed=4)
    raw = calibrate_rig_from_views(
        main, assi, BOARD, SIZE, SIZE, params=CalibrationParams(eccentricity_passes=0)
    )
    fixed = calibrate_rig_from_views(main, assi, BOARD, SIZE, SIZE)
    base = float(np.linalg.norm(T_RIG))
    raw_ppm = 1e6 * abs(raw.baseline_mm - base) / base
    fixed_ppm = 1e6 * abs(fixed.baseline_mm - base) / base
    raw_f = abs(raw.main.camera_matrix[0, 0] - K_MAIN[0, 0])
    fixed_f = abs(fixed.main.camera_matrix[0, 0] - K_MAIN[0, 0])
    # The exact bias (~0.05-0.2 px here) moves an uncorrected calibration measurably ...
    assert raw_ppm > 100 or raw_f > 0.1, (raw_ppm, raw_f)
    # ... and the corrected one lands on the truth (no noise: only the model's approximations).
    assert fixed_ppm < 0.1 * raw_ppm and fixed_ppm < 30, (raw_ppm, fixed_ppm)
    assert fixed_f < 0.02, (raw_f, fixed_f)
    assert fixed.rms_px < 0.2 * raw.rms_px
    info = fixed.eccentricity
    assert info["applied"] and info["passes"] == 2
    # The dot size through the lens: a pinhole unit ellipse would read it 1.1 % (0.15 mm) small.
    assert abs(info["main"]["dot_diameter_mm"] - 2 * RADIUS_MM) < 0.02
    assert abs(info["assistant"]["dot_diameter_mm"] - 2 * RADIUS_MM) < 0.02
    assert 0.02 < info["main"]["bias_px_median"] < 0.5
    assert fixed.to_dict()["eccentricity_correction"] == info


def test_views_without_dot_sizes_and_chessboards_are_left_alone() -> None:
    main, assi = _views(seed=5, n_views=6)
    bare = [BoardView(v.board_ij, v.image_px, v.method) for v in main]
    assert debias_views(bare, BOARD, K_MAIN, D_MAIN) is None
    res = calibrate_rig_from_views(
        bare, [BoardView(v.board_ij, v.image_px, v.method) for v in assi], BOARD, SIZE, SIZE
    )
    assert res.eccentricity == {"applied": False, "reason": "the views carry no dot sizes"}
    chess = Board(kind="chessboard", cols=9, rows=7, spacing_mm=30.0)
    res = calibrate_rig_from_views(main, assi, chess, SIZE, SIZE)
    assert res.eccentricity["applied"] is False
