"""Binocular rig calibration from images of a planar board (Zhang's method, paper section 3.2).

The paper calibrates the rigid main/assistant rig with Zhang's method to get the initial
intrinsics and the rig constraint (R, T from main to assistant) for its rig bundle adjustment.
OpenCV does the numerics:

1. the board is found per image (`ivmp_core.calibration.board.detect_board`);
2. each camera is calibrated alone with `cv2.calibrateCameraExtended` on every view in which
   *it* saw the board (pairs the other camera missed still help its intrinsics) -- this also
   gives the parameters' standard deviations;
3. pairs whose single-view relative poses (from the two mono board poses) disagree with the
   others are rejected: a chessboard or circle grid whose point order flipped in one camera,
   or a rig that moved;
4. `cv2.stereoCalibrateExtended` refines both cameras' intrinsics and R, T jointly over the
   pairs (CALIB_USE_INTRINSIC_GUESS, seeded by step 2), which is what Bouguet's toolbox does
   (its global stereo optimisation) and the maximum-likelihood estimate for a rigid rig. On
   DICe's narrow-field rig (f ~ 12 000 px) the mono intrinsics are weakly determined along
   the focal length / distance direction, and holding them fixed leaves a systematic stereo
   misfit (RMS 0.62 px against 0.47 px joint, and single-pair relative rotations drifting by
   0.8 deg with the board pose); on Bouguet's rig both give the same numbers.
   It starts from the CALIB_FIX_INTRINSIC solution (mono intrinsics held, R and T
   estimated), which is kept instead when the joint one fits worse or moves a focal length
   by more than 20 % -- OpenCV warns the joint problem can diverge.
   `CalibrationParams.joint_refinement=False` always keeps the fixed-intrinsics solution;
5. standard deviations of every parameter from the Jacobian at the solution
   (`ivmp_core.calibration.rig_quality`); the mono ones (from `calibrateCameraExtended`) stay in the
   report beside the mono values;
6. circle boards: the dot centres are corrected for perspective eccentricity with the poses
   and dot size of the solution (`ivmp_core.calibration.plate_eccentricity`) and steps 2-5 run again,
   twice (`CalibrationParams.eccentricity_passes`); on the simulated 28 mm plate this moved the
   baseline by ~40 ppm and the focal lengths by ~0.08 px, 14-39 of their sigmas.

Frames and units: `assistant_from_main` maps main-camera coordinates to assistant-camera
coordinates, x_a = R x_m + t, t in mm (OpenCV stereoCalibrate's R, T). Distortion in OpenCV
order (k1, k2, p1, p2, k3). Pixel convention: the centre of the first (top-left) pixel is
(0, 0), u to the right, v down -- OpenCV's and Bouguet's toolbox's convention.

The rig calibration, its eccentricity passes and the covariance of its parameters are one
estimation (~550 lines) whose pieces share the board views and the solver state; the plate
eccentricity is `plate_eccentricity` and the quality figures `rig_quality`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from ivmp_core.calibration.board import Board, BoardNotFound, BoardView, detect_board
from ivmp_core.calibration.plate_eccentricity import debias_views
from ivmp_core.calibration.rig_quality import (
    COVARIANCE_PARAMETERS,
    angle_deg,
    epipolar_rms_px,
    medoid_pose,
    relative_pose,
    rig_std,
)
from ivmp_core.errors import InputError
from ivmp_core.params import Params

PIXEL_CONVENTION = "centre of the first (top-left) pixel = (0, 0); u right, v down"
# A stated type-B term: rendered plates (sharp, bright 28 mm dots, s ~ 0.004 px) show a
# calibration error 1.2x what s alone gives (chi2/dof 1.51, `bench/calibration_honesty.py`);
# see `rig_quality`. It is negligible beside real images' residuals (0.05-0.5 px).
CENTRING_FLOOR_PX = 0.0025
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_TERM = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)


class CalibrationParams(Params):
    """Settings of `calibrate_rig`."""

    fix_k3: bool = False
    """Hold k3 at 0 (Bouguet's toolbox default); OpenCV estimates it by default."""
    joint_refinement: bool = True
    """Refine both cameras' intrinsics with R, T over the pairs (else hold the mono ones)."""
    min_pairs: int = Field(default=3, ge=3)
    min_points: int = Field(default=6, ge=4)
    """Least number of board points a view (or a pair, in common) must show."""
    eccentricity_passes: int = Field(default=2, ge=0, le=10)
    """Circle boards: correct the dot centres for perspective eccentricity and calibrate again,
    this many times (`ivmp_core.calibration.plate_eccentricity`); 0 = use the ellipse centres."""
    centring_floor_px: float = Field(default=CENTRING_FLOOR_PX, ge=0.0, le=1.0, allow_inf_nan=False)
    """Systematic centring term (px) added in quadrature to the residual sigma in the
    parameters' covariance (`rig_quality`); 0 = the residuals alone."""
    max_pair_rotation_deg: float = Field(default=10.0, gt=0)
    max_pair_offset_fraction: float = Field(default=0.25, gt=0)
    """A pair's own relative pose may differ from the pairs' medoid by at most this rotation
    and this fraction of the baseline, or the pair is rejected."""


@dataclass(frozen=True)
class CameraCalibration:
    """One camera's intrinsics.

    camera_matrix: (3, 3) float64, px. dist: (5,) k1, k2, p1, p2, k3 (dimensionless).
    std: (9,) 1-sigma of fx, fy, cx, cy (px), k1, k2, p1, p2, k3 (0 where held fixed).
    image_size_px: (width, height).
    mono_*: the camera's own calibration (`cv2.calibrateCameraExtended`) on `views`, with its
    RMS, per-view RMS (px) and standard deviations; equal to the above without joint refinement.
    """

    camera_matrix: np.ndarray
    dist: np.ndarray
    std: np.ndarray
    image_size_px: tuple[int, int]
    views: tuple[str, ...]
    mono_camera_matrix: np.ndarray
    mono_dist: np.ndarray
    mono_std: np.ndarray
    mono_rms_px: float
    mono_per_view_rms_px: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            **_intrinsics_dict(self.camera_matrix, self.dist, self.std),
            "image_size_px": list(self.image_size_px),
            "mono": {
                **_intrinsics_dict(self.mono_camera_matrix, self.mono_dist, self.mono_std),
                "rms_px": self.mono_rms_px,
                "n_views": len(self.views),
                "per_view_rms_px": dict(
                    zip(self.views, map(float, self.mono_per_view_rms_px), strict=True)
                ),
            },
        }


def _intrinsics_dict(k: np.ndarray, dist: np.ndarray, std: np.ndarray) -> dict[str, Any]:
    return {
        "fx": float(k[0, 0]),
        "fy": float(k[1, 1]),
        "cx": float(k[0, 2]),
        "cy": float(k[1, 2]),
        "dist": [float(x) for x in dist],
        "std": {n: float(s) for n, s in zip(INTRINSIC_NAMES, std, strict=True)},
    }


@dataclass(frozen=True)
class RigCalibration:
    """Result of `calibrate_rig`.

    rotation: (3, 3), t_mm: (3,) of assistant_from_main (x_a = R x_m + t).
    rotation_vector_std_rad, t_mm_std: (3,) their 1-sigma (Jacobian at the solution).
    rms_px: stereo RMS reprojection error over both cameras and all pairs used (OpenCV's).
    per_pair_rms_px: (n_pairs, 2) RMS per pair, main and assistant, px.
    pair_rotation_deg: (n_pairs,) angle between each pair's own relative rotation (from its
    two board poses under the final intrinsics) and R; pair_t_mm: (n_pairs, 3) each pair's
    own relative t, mm -- their scatter shows how well one rigid transform fits all pairs.
    epipolar_rms_px: RMS distance of assistant points to their epipolar lines, px.
    rejected: (pair name, reason) of the pairs not used.
    """

    main: CameraCalibration
    assistant: CameraCalibration
    rotation: np.ndarray
    t_mm: np.ndarray
    rotation_vector_std_rad: np.ndarray
    t_mm_std: np.ndarray
    rms_px: float
    pairs: tuple[str, ...]
    per_pair_rms_px: np.ndarray
    pair_rotation_deg: np.ndarray
    pair_t_mm: np.ndarray
    epipolar_rms_px: float
    board: Board
    refinement: str
    rejected: tuple[tuple[str, str], ...] = field(default=())
    eccentricity: dict[str, Any] = field(default_factory=dict)
    covariance: np.ndarray | None = None  # (24, 24), `rig_quality.COVARIANCE_PARAMETERS`
    residual_sigma_px: float = float("nan")  # a posteriori, per coordinate
    centring_floor_px: float = 0.0  # added to it in quadrature in `covariance`

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.t_mm))

    def to_dict(self) -> dict[str, Any]:
        rvec = cv2.Rodrigues(self.rotation)[0].ravel()
        u = self.t_mm / max(self.baseline_mm, 1e-300)
        return {
            "rms_px": self.rms_px,
            "main": self.main.to_dict(),
            "assistant": self.assistant.to_dict(),
            "assistant_from_main": {
                "R": self.rotation.tolist(),
                "t_mm": self.t_mm.tolist(),
                "t_mm_std": self.t_mm_std.tolist(),
                "rotation_vector_deg": np.degrees(rvec).tolist(),
                "rotation_vector_std_deg": np.degrees(self.rotation_vector_std_rad).tolist(),
                "rotation_angle_deg": float(np.degrees(np.linalg.norm(rvec))),
                "pair_rotation_deg_rms": float(np.sqrt(np.mean(self.pair_rotation_deg**2))),
                "pair_t_mm_std": self.pair_t_mm.std(axis=0, ddof=1).tolist(),
            },
            "baseline_mm": self.baseline_mm,
            # Along t the components' variances add up; correlations are ignored.
            "baseline_mm_std": float(np.sqrt(np.sum((u * self.t_mm_std) ** 2))),
            "epipolar_rms_px": self.epipolar_rms_px,
            "refinement": self.refinement,
            "board": self.board.model_dump(),
            "pairs_used": len(self.pairs),
            "per_pair_rms_px": {
                name: {"main": float(e[0]), "assistant": float(e[1])}
                for name, e in zip(self.pairs, self.per_pair_rms_px, strict=True)
            },
            "pairs_rejected": [{"pair": p, "reason": r} for p, r in self.rejected],
            "eccentricity_correction": self.eccentricity,
            "covariance": None
            if self.covariance is None
            else {
                "parameters": list(COVARIANCE_PARAMETERS),
                "matrix": self.covariance.tolist(),
                "residual_sigma_px": self.residual_sigma_px,
                "centring_floor_px": self.centring_floor_px,
            },
            "pixel_convention": PIXEL_CONVENTION,
            "distortion_model": "OpenCV k1, k2, p1, p2, k3",
        }


def calibrate_rig(
    main_images: Sequence[np.ndarray],
    assistant_images: Sequence[np.ndarray],
    board: Board,
    names: Sequence[str] | None = None,
    params: CalibrationParams | None = None,
) -> RigCalibration:
    """Detect the board in every image pair and calibrate the rig.

    Args:
        main_images, assistant_images: equally long sequences of (H, W) grey images (uint8,
            uint16 or float), pair k taken at the same instant; all images of one camera
            have one size (the two cameras may differ).
        board: board kind, size and spacing (mm).
        names: one name per pair for the report (default "pair000", ...).
        params: settings; defaults when None.

    Raises:
        InputError: unequal counts, mixed image sizes within a camera, colour images, or
            fewer than `params.min_pairs` usable pairs (the message gives each pair's reason).
    """
    if len(main_images) != len(assistant_images):
        raise InputError(
            f"{len(main_images)} main images but {len(assistant_images)} assistant images"
        )
    sizes = []
    for camera, images in (("main", main_images), ("assistant", assistant_images)):
        if not images:
            raise InputError(f"no {camera} images")
        shapes = sorted({np.asarray(im).shape[:2] for im in images})
        if len(shapes) > 1:
            raise InputError(
                f"{camera} images have different sizes: "
                + ", ".join(f"{w} x {h} px" for h, w in shapes)
            )
        sizes.append((int(shapes[0][1]), int(shapes[0][0])))
    main_views = [detect_board(im, board) for im in main_images]
    assistant_views = [detect_board(im, board) for im in assistant_images]
    return calibrate_rig_from_views(
        main_views, assistant_views, board, sizes[0], sizes[1], names, params
    )


def calibrate_rig_from_views(
    main_views: Sequence[BoardView | BoardNotFound],
    assistant_views: Sequence[BoardView | BoardNotFound],
    board: Board,
    main_size_px: tuple[int, int],
    assistant_size_px: tuple[int, int],
    names: Sequence[str] | None = None,
    params: CalibrationParams | None = None,
) -> RigCalibration:
    """Calibrate the rig from board detections (pair k = main_views[k], assistant_views[k]).

    Args:
        main_views, assistant_views: per pair, the board found (image points px) or not.
        board: the board (its spacing sets the scale of t_mm).
        main_size_px, assistant_size_px: (width, height) of each camera's images.
        names: one name per pair; params: settings.

    Raises:
        InputError: unequal counts, or fewer than `params.min_pairs` usable pairs / views of
            a camera (the message lists why pairs were rejected).
    """
    params = params or CalibrationParams()
    cal = _calibrate_once(
        main_views, assistant_views, board, main_size_px, assistant_size_px, names, params
    )
    if board.kind != "circles" or params.eccentricity_passes == 0:
        why = "not a circle board" if board.kind != "circles" else "switched off"
        return replace(cal, eccentricity={"applied": False, "reason": why})
    for _ in range(params.eccentricity_passes):
        fixed = [
            debias_views(views, board, cam.camera_matrix, cam.dist)
            for views, cam in ((main_views, cal.main), (assistant_views, cal.assistant))
        ]
        if fixed[0] is None or fixed[1] is None:
            return replace(
                cal, eccentricity={"applied": False, "reason": "the views carry no dot sizes"}
            )
        cal = _calibrate_once(
            fixed[0].views, fixed[1].views, board, main_size_px, assistant_size_px, names, params
        )
    info: dict[str, Any] = {"applied": True, "passes": params.eccentricity_passes}
    for cam, f in zip(("main", "assistant"), fixed, strict=True):
        assert f is not None
        info[cam] = {
            "dot_diameter_mm": 2.0 * f.dot_radius_mm,
            "bias_px_median": float(np.median(f.bias_px)),
            "bias_px_max": float(f.bias_px.max()),
        }
    return replace(cal, eccentricity=info)


def _calibrate_once(
    main_views: Sequence[BoardView | BoardNotFound],
    assistant_views: Sequence[BoardView | BoardNotFound],
    board: Board,
    main_size_px: tuple[int, int],
    assistant_size_px: tuple[int, int],
    names: Sequence[str] | None,
    params: CalibrationParams,
) -> RigCalibration:
    """One calibration of the rig from the given image points (steps 2-5 of the docstring)."""
    if len(main_views) != len(assistant_views):
        raise InputError(f"{len(main_views)} main views but {len(assistant_views)} assistant views")
    names = list(names) if names is not None else [f"pair{k:03d}" for k in range(len(main_views))]
    if len(names) != len(main_views):
        raise InputError(f"{len(names)} names for {len(main_views)} pairs")

    rejected: dict[int, str] = {}
    for k, pair in enumerate(zip(main_views, assistant_views, strict=True)):
        why = [
            f"{cam}: {_why_unusable(v, params)}"
            for cam, v in zip(("main", "assistant"), pair, strict=True)
            if _why_unusable(v, params)
        ]
        if why:
            rejected[k] = "; ".join(why)

    flags = cv2.CALIB_FIX_K3 if params.fix_k3 else 0
    mono = []
    for cam, views, size in (
        ("main", main_views, main_size_px),
        ("assistant", assistant_views, assistant_size_px),
    ):
        use = [k for k, v in enumerate(views) if not _why_unusable(v, params)]
        if len(use) < params.min_pairs:
            raise InputError(
                f"board found in only {len(use)} {cam} image(s), need {params.min_pairs}: "
                + _reasons(rejected, names)
            )
        mono.append(_calibrate_camera(views, use, names, board, size, flags))
    (cam_m, poses_m), (cam_a, poses_a) = mono

    common: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for k in range(len(names)):
        if k not in rejected:
            m, a = _view(main_views[k]), _view(assistant_views[k])
            common[k] = _common(m, a)
            if len(common[k][0]) < params.min_points:
                rejected[k] = f"only {len(common[k][0])} board points seen by both cameras"
                del common[k]
    rel = {k: relative_pose(poses_m[k], poses_a[k]) for k in common}
    if len(rel) >= 3:
        ref_r, ref_t = rel[medoid_pose(rel)]
        limit_mm = params.max_pair_offset_fraction * float(np.linalg.norm(ref_t))
        for k in list(rel):
            ang, off = angle_deg(rel[k][0], ref_r), float(np.linalg.norm(rel[k][1] - ref_t))
            if ang > params.max_pair_rotation_deg or off > limit_mm:
                rejected[k] = (
                    f"its relative pose differs from the other pairs' by {ang:.1f} deg and "
                    f"{off:.1f} mm (point order flipped in one camera, or the rig moved)"
                )
                del rel[k]
    used = [k for k in common if k in rel]
    if len(used) < params.min_pairs:
        raise InputError(
            f"{len(used)} usable image pair(s), need {params.min_pairs}: "
            + _reasons(rejected, names)
        )

    obj = [_view(main_views[k]).object_points_mm(board)[common[k][0]] for k in used]
    img_m = [_view(main_views[k]).image_px[common[k][0]] for k in used]
    img_a = [_view(assistant_views[k]).image_px[common[k][1]] for k in used]
    seed = (
        (cam_m.mono_camera_matrix, cam_m.mono_dist),
        (cam_a.mono_camera_matrix, cam_a.mono_dist),
    )
    fixed = _stereo(obj, img_m, img_a, seed, main_size_px, cv2.CALIB_FIX_INTRINSIC)
    refinement = "fix_intrinsic"
    rms, cams, rot, t, rvecs, tvecs, per_view = fixed
    if params.joint_refinement:
        joint = _stereo(
            obj,
            img_m,
            img_a,
            seed,
            main_size_px,
            cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS | flags,
            (fixed[2], fixed[3]),
        )
        # OpenCV warns that the joint problem can diverge: keep it only if it fits better
        # and its focal lengths stay within 20 % of the mono ones.
        ratio = [joint[1][c][0][0, 0] / seed[c][0][0, 0] for c in (0, 1)]
        if joint[0] <= fixed[0] + 1e-9 and all(0.8 < r < 1.25 for r in ratio):
            rms, cams, rot, t, rvecs, tvecs, per_view = joint
            refinement = "joint"
        else:
            refinement = "fix_intrinsic (joint refinement diverged)"
    std = rig_std(
        obj,
        img_m,
        img_a,
        cams[0],
        cams[1],
        cv2.Rodrigues(rot)[0],
        t,
        rvecs,
        tvecs,
        params.fix_k3,
        params.centring_floor_px,
    )
    single = [
        _single_pair_pose(o, pm, pa, cams) for o, pm, pa in zip(obj, img_m, img_a, strict=True)
    ]
    if refinement == "joint":
        cam_m = replace(cam_m, camera_matrix=cams[0][0], dist=cams[0][1], std=std.main)
        cam_a = replace(cam_a, camera_matrix=cams[1][0], dist=cams[1][1], std=std.assistant)
    return RigCalibration(
        main=cam_m,
        assistant=cam_a,
        rotation=rot,
        t_mm=t,
        rotation_vector_std_rad=std.rotation_vector_rad,
        t_mm_std=std.t_mm,
        rms_px=rms,
        pairs=tuple(names[k] for k in used),
        per_pair_rms_px=per_view,
        pair_rotation_deg=np.array([angle_deg(r, rot) for r, _ in single]),
        pair_t_mm=np.array([tt for _, tt in single]),
        epipolar_rms_px=epipolar_rms_px(img_m, img_a, cams[0], cams[1], rot, t),
        board=board,
        refinement=refinement,
        rejected=tuple((names[k], rejected[k]) for k in sorted(rejected)),
        covariance=std.covariance,
        residual_sigma_px=std.sigma_px,
        centring_floor_px=std.centring_floor_px,
    )


_Cameras = tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _stereo(
    obj: list[np.ndarray],
    img_m: list[np.ndarray],
    img_a: list[np.ndarray],
    cams: _Cameras,
    size: tuple[int, int],
    flags: int,
    guess: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, _Cameras, np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray], np.ndarray]:
    """cv2.stereoCalibrateExtended -> (rms px, ((K, dist) main, (K, dist) assistant), R, t mm,
    board rvecs, board tvecs (main camera), per-pair RMS (n, 2))."""
    r0, t0 = guess if guess is not None else (np.eye(3), np.zeros(3))
    rms, k1, d1, k2, d2, rot, t, _e, _f, rvecs, tvecs, per_view = cv2.stereoCalibrateExtended(
        [o.astype(np.float32) for o in obj],
        [p.astype(np.float32).reshape(-1, 1, 2) for p in img_m],
        [p.astype(np.float32).reshape(-1, 1, 2) for p in img_a],
        cams[0][0].copy(),
        cams[0][1].copy(),
        cams[1][0].copy(),
        cams[1][1].copy(),
        size,
        np.array(r0, np.float64),
        np.array(t0, np.float64).reshape(3, 1),
        flags=flags,
        criteria=_TERM,
    )
    out_cams = (
        (np.asarray(k1, np.float64), np.ravel(d1)[:5].astype(np.float64)),
        (np.asarray(k2, np.float64), np.ravel(d2)[:5].astype(np.float64)),
    )
    return (
        float(rms),
        out_cams,
        np.asarray(rot, np.float64),
        np.asarray(t, np.float64).ravel(),
        [np.ravel(r) for r in rvecs],
        [np.ravel(x) for x in tvecs],
        np.asarray(per_view, np.float64).reshape(-1, 2),
    )


def _single_pair_pose(
    obj: np.ndarray,
    main_px: np.ndarray,
    assistant_px: np.ndarray,
    cams: _Cameras,
) -> tuple[np.ndarray, np.ndarray]:
    """assistant_from_main from one pair alone (board pose in each camera, final intrinsics)."""
    poses = []
    for (kmat, dist), pts in zip(cams, (main_px, assistant_px), strict=True):
        _ok, r, t = cv2.solvePnP(obj, pts.reshape(-1, 1, 2), kmat, dist)
        poses.append((cv2.Rodrigues(r)[0], np.ravel(t)))
    return relative_pose(poses[0], poses[1])


def _view(view: BoardView | BoardNotFound) -> BoardView:
    assert isinstance(view, BoardView), "only usable views reach here"
    return view


def _why_unusable(view: BoardView | BoardNotFound, params: CalibrationParams) -> str:
    if isinstance(view, BoardNotFound):
        return view.reason
    if len(view.board_ij) < params.min_points:
        return f"only {len(view.board_ij)} board points"
    return ""


def _reasons(rejected: dict[int, str], names: Sequence[str]) -> str:
    return "; ".join(f"{names[k]}: {r}" for k, r in sorted(rejected.items())) or "no pairs"


def _calibrate_camera(
    views: Sequence[BoardView | BoardNotFound],
    use: list[int],
    names: Sequence[str],
    board: Board,
    size: tuple[int, int],
    flags: int,
) -> tuple[CameraCalibration, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """Mono calibration on views `use`; returns the camera and main_from_board per view."""
    obj = [_view(views[k]).object_points_mm(board).astype(np.float32) for k in use]
    img = [_view(views[k]).image_px.astype(np.float32).reshape(-1, 1, 2) for k in use]
    rms, kmat, dist, rvecs, tvecs, std, _std_ext, per_view = cv2.calibrateCameraExtended(
        obj, img, size, np.eye(3), np.zeros(5), flags=flags, criteria=_TERM
    )
    kmat = np.asarray(kmat, np.float64)
    dist = np.asarray(dist, np.float64).ravel()[:5]
    std = np.asarray(std, np.float64).ravel()[:9]
    cam = CameraCalibration(
        camera_matrix=kmat,
        dist=dist,
        std=std,
        image_size_px=(int(size[0]), int(size[1])),
        views=tuple(names[k] for k in use),
        mono_camera_matrix=kmat,
        mono_dist=dist,
        mono_std=std,
        mono_rms_px=float(rms),
        mono_per_view_rms_px=np.asarray(per_view, np.float64).ravel(),
    )
    poses = {
        k: (cv2.Rodrigues(r)[0], np.asarray(t, np.float64).ravel())
        for k, r, t in zip(use, rvecs, tvecs, strict=True)
    }
    return cam, poses


def _common(m: BoardView, a: BoardView) -> tuple[np.ndarray, np.ndarray]:
    """Row indices into m and a of the board points both views saw, in m's order."""
    where = {(i, j): n for n, (i, j) in enumerate(a.board_ij.tolist())}
    pairs = [(n, where[(i, j)]) for n, (i, j) in enumerate(m.board_ij.tolist()) if (i, j) in where]
    arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]
