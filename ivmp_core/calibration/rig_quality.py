"""Quality measures of a stereo rig calibration: parameter standard deviations, the agreement
of single-pair relative poses, and the epipolar error.

`cv2.stereoCalibrate` returns no uncertainty. Its problem is ordinary least squares in all
pixel residuals of both cameras, with parameters: both cameras' intrinsics (fx, fy, cx, cy,
k1, k2, p1, p2[, k3]), the rig transform (rotation vector, t in mm) and one board pose per
pair in the main camera; the assistant sees the board through pose_a = rig o pose_m. The
Jacobian comes from `cv2.projectPoints` and the chain rule through `cv2.composeRT`, and the
covariance is the usual s^2 (J^T J)^-1 with s^2 = SSR / (m - p). That is the linearised
covariance of the joint solution; at a CALIB_FIX_INTRINSIC solution it still gives R, t
sigmas that account for the intrinsics' own uncertainty (as estimated from the pairs).

A systematic centring error that is the same wherever a dot falls in the image (illumination
and blur pull every centre slightly, the same way in every view) leaves no residual: the
distortion terms absorb it. s^2 alone then understates the covariance when the random part is
tiny (sharp, bright plate dots: s ~ 0.004 px). `centring_floor_px` carries it as a stated
type-B term, s_eff^2 = s^2 + floor^2, which matters only where s is of the floor's size.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

_N_INTRINSICS = 9  # fx, fy, cx, cy, k1, k2, p1, p2, k3
_INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
# Order of `RigStd.covariance`: each camera's intrinsics, then assistant_from_main's rotation
# vector (rad) and t (mm), as OpenCV's stereoCalibrate parametrises them.
COVARIANCE_PARAMETERS = (
    *(f"main.{n}" for n in _INTRINSICS),
    *(f"assistant.{n}" for n in _INTRINSICS),
    "rotation_vector_x_rad",
    "rotation_vector_y_rad",
    "rotation_vector_z_rad",
    "t_x_mm",
    "t_y_mm",
    "t_z_mm",
)


@dataclass(frozen=True)
class RigStd:
    """1-sigma standard deviations.

    main, assistant: (9,) fx, fy, cx, cy (px), k1, k2, p1, p2, k3 (0 where held fixed).
    rotation_vector_rad: (3,) of assistant_from_main's rotation vector; t_mm: (3,).
    sigma_px: a-posteriori residual standard deviation (per coordinate), px.
    centring_floor_px: the stated systematic centring term added to it in quadrature, px.
    covariance: (24, 24) joint covariance of `COVARIANCE_PARAMETERS` (zero row and column
        for a parameter held fixed): what the adjustment needs to propagate the calibration.
    """

    main: np.ndarray
    assistant: np.ndarray
    rotation_vector_rad: np.ndarray
    t_mm: np.ndarray
    sigma_px: float
    centring_floor_px: float
    covariance: np.ndarray


def rig_std(
    object_points_mm: Sequence[np.ndarray],
    main_px: Sequence[np.ndarray],
    assistant_px: Sequence[np.ndarray],
    main_camera: tuple[np.ndarray, np.ndarray],
    assistant_camera: tuple[np.ndarray, np.ndarray],
    rig_rvec: np.ndarray,
    rig_t_mm: np.ndarray,
    board_rvecs: Sequence[np.ndarray],
    board_tvecs_mm: Sequence[np.ndarray],
    fix_k3: bool = False,
    centring_floor_px: float = 0.0,
) -> RigStd:
    """Linearised standard deviations of every stereo calibration parameter.

    Args:
        object_points_mm: per pair (n_k, 3) board points, board frame, mm.
        main_px, assistant_px: per pair (n_k, 2) observed image points, px.
        main_camera, assistant_camera: (camera matrix (3, 3), dist (5,)) at the solution.
        rig_rvec, rig_t_mm: (3,) assistant_from_main at the solution.
        board_rvecs, board_tvecs_mm: per pair (3,) main_from_board at the solution.
        fix_k3: k3 was held fixed (its column is left out).
        centring_floor_px: systematic centring term (px) added in quadrature to the residual
            sigma (module docstring); 0 = the residuals alone.
    """
    keep = np.ones(_N_INTRINSICS, bool)
    if fix_k3:
        keep[8] = False
    ni = int(keep.sum())
    n_pairs = len(object_points_mm)
    p = 2 * ni + 6 + 6 * n_pairs
    rig_r = np.asarray(rig_rvec, np.float64).reshape(3, 1)
    rig_t = np.asarray(rig_t_mm, np.float64).reshape(3, 1)
    blocks, residuals = [], []
    for k in range(n_pairs):
        obj = np.asarray(object_points_mm[k], np.float64).reshape(-1, 3)
        rm = np.asarray(board_rvecs[k], np.float64).reshape(3, 1)
        tm = np.asarray(board_tvecs_mm[k], np.float64).reshape(3, 1)
        ra, ta, dra_drm, dra_dtm, dra_drr, dra_dtr, dta_drm, dta_dtm, dta_drr, dta_dtr = (
            cv2.composeRT(rm, tm, rig_r, rig_t)
        )
        pose_col = 2 * ni + 6 + 6 * k
        for cam, (kmat, dist), pts, (r, t) in (
            (0, main_camera, main_px[k], (rm, tm)),
            (1, assistant_camera, assistant_px[k], (ra, ta)),
        ):
            proj, jac = cv2.projectPoints(obj, r, t, kmat, np.asarray(dist, np.float64).ravel())
            residuals.append(
                (np.asarray(pts, np.float64).reshape(-1, 2) - proj.reshape(-1, 2)).ravel()
            )
            j = np.zeros((jac.shape[0], p))
            # projectPoints' columns: rvec(3) tvec(3) fx fy cx cy dist(5)
            j[:, cam * ni : (cam + 1) * ni] = jac[:, 6:15][:, keep]
            d_pose = jac[:, 0:6]
            if cam == 0:
                j[:, pose_col : pose_col + 6] = d_pose
            else:
                d_pose_m = np.block([[dra_drm, dra_dtm], [dta_drm, dta_dtm]])
                d_rig = np.block([[dra_drr, dra_dtr], [dta_drr, dta_dtr]])
                j[:, pose_col : pose_col + 6] = d_pose @ d_pose_m
                j[:, 2 * ni : 2 * ni + 6] = d_pose @ d_rig
            blocks.append(j)
    jac_all = np.vstack(blocks)
    res = np.concatenate(residuals)
    dof = max(len(res) - p, 1)
    s2 = float(res @ res) / dof
    s2_eff = s2 + centring_floor_px**2
    # Columns span ~10 orders of magnitude (pose in mm vs k3): equilibrate before inverting,
    # or a truncated pseudo-inverse silently drops the weak directions -- the uncertain ones.
    scale = np.linalg.norm(jac_all, axis=0)
    scale[scale == 0] = 1.0
    js = jac_all / scale
    try:
        normal_inv = np.linalg.inv(js.T @ js)
    except np.linalg.LinAlgError:  # a degenerate set of views: report what is determined
        normal_inv = np.linalg.pinv(js.T @ js)
    cov = s2_eff * normal_inv / np.outer(scale, scale)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))

    def intrinsics(cam: int) -> np.ndarray:
        out = np.zeros(_N_INTRINSICS)
        out[keep] = std[cam * ni : (cam + 1) * ni]
        return out

    rows = np.r_[np.flatnonzero(keep), _N_INTRINSICS + np.flatnonzero(keep), 18 + np.arange(6)]
    joint = np.zeros((len(COVARIANCE_PARAMETERS),) * 2)
    joint[np.ix_(rows, rows)] = cov[: 2 * ni + 6, : 2 * ni + 6]

    return RigStd(
        main=intrinsics(0),
        assistant=intrinsics(1),
        rotation_vector_rad=std[2 * ni : 2 * ni + 3],
        t_mm=std[2 * ni + 3 : 2 * ni + 6],
        sigma_px=float(np.sqrt(s2)),
        centring_floor_px=float(centring_floor_px),
        covariance=0.5 * (joint + joint.T),
    )


def relative_pose(
    main_from_board: tuple[np.ndarray, np.ndarray],
    assistant_from_board: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """assistant_from_main (R (3, 3), t (3,) mm) from the two cameras' board poses
    (R (3, 3), t (3,) mm) of one pair."""
    r = assistant_from_board[0] @ main_from_board[0].T
    return r, assistant_from_board[1] - r @ main_from_board[1]


def angle_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    """Angle of the rotation r1 r2^T, deg."""
    c = (np.trace(r1 @ np.asarray(r2).T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def medoid_pose(poses: dict[int, tuple[np.ndarray, np.ndarray]]) -> int:
    """Key of the pose closest to all others (rotation angle in deg plus offset in units of
    the median baseline, in deg-equivalent radians): robust to a minority of flipped pairs."""
    keys = list(poses)
    base = float(np.median([np.linalg.norm(poses[k][1]) for k in keys])) or 1.0

    def cost(k: int) -> float:
        return sum(
            angle_deg(poses[k][0], poses[j][0])
            + float(np.degrees(np.linalg.norm(poses[k][1] - poses[j][1]) / base))
            for j in keys
        )

    return min(keys, key=cost)


def epipolar_rms_px(
    main_px: Sequence[np.ndarray],
    assistant_px: Sequence[np.ndarray],
    main_camera: tuple[np.ndarray, np.ndarray],
    assistant_camera: tuple[np.ndarray, np.ndarray],
    rotation: np.ndarray,
    t_mm: np.ndarray,
) -> float:
    """RMS distance (px, undistorted assistant image) of assistant points to the epipolar
    lines of their main points; inputs as in `rig_std`, rotation/t_mm = assistant_from_main."""
    t = np.asarray(t_mm, np.float64).ravel()
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    km, dm = main_camera
    ka, da = assistant_camera
    f = np.linalg.inv(ka).T @ tx @ rotation @ np.linalg.inv(km)
    sq = []
    for pm, pa in zip(main_px, assistant_px, strict=True):
        um = cv2.undistortPoints(np.asarray(pm, np.float64).reshape(-1, 1, 2), km, dm, P=km)
        ua = cv2.undistortPoints(np.asarray(pa, np.float64).reshape(-1, 1, 2), ka, da, P=ka)
        hm = np.column_stack([um.reshape(-1, 2), np.ones(len(um))])
        ha = np.column_stack([ua.reshape(-1, 2), np.ones(len(ua))])
        lines = hm @ f.T
        sq.append((np.sum(lines * ha, axis=1) / np.hypot(lines[:, 0], lines[:, 1])) ** 2)
    return float(np.sqrt(np.mean(np.concatenate(sq))))
