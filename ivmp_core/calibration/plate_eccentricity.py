"""Eccentricity correction of a dot plate's image points (perspective centre bias).

A dot's measured centre is the centre of its image ellipse, which under central projection is
not the image of the dot's centre (`ivmp_core.targets.centre_bias`): for the simulated 28 mm
plate dots at 2.2-3.6 m and 10-30 deg tilt the difference is 0.02-0.08 px, systematic with the
plate's pose, and it pulls a calibration's focal length and baseline by many of their own
sigmas. Given a calibration, each view's board pose comes from `cv2.solvePnP` on the measured
points; with the pose, the dot size and the board plane the bias of every point is predicted
and subtracted from the *measured* centre, and the rig is calibrated again (the binocular
module does two such passes).

The dot size is measured, not assumed: the ratio of each dot's measured semi-major axis to the
one a 1 mm radius dot would have at that pose through the lens (`distorted_images_px`: an
ellipse fit measures the distorted image, which under the test rig's k1 = -0.12 is a median
1.1 % smaller than the pinhole ellipse), medianed over every dot of every view of the camera.
A board given without sizes (chessboards, or views from elsewhere) is left as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ivmp_core.calibration.board import Board, BoardNotFound, BoardView
from ivmp_core.targets.centre_bias import centre_bias_px, distorted_images_px


@dataclass(frozen=True)
class Debiased:
    """One camera's corrected views and what the correction did.

    views: the input views with `image_px` corrected (BoardNotFound passed through).
    dot_radius_mm: the dot radius measured from the images.
    bias_px: (n,) length of every applied correction, px, over all views.
    """

    views: list[BoardView | BoardNotFound]
    dot_radius_mm: float
    bias_px: np.ndarray


def _pose(
    view: BoardView, board: Board, k: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) board points in the camera frame (mm) and the board normal, from solvePnP."""
    obj = view.object_points_mm(board)
    _ok, rvec, tvec = cv2.solvePnP(obj, view.image_px.reshape(-1, 1, 2), k, dist)
    rot = cv2.Rodrigues(rvec)[0]
    return obj @ rot.T + np.ravel(tvec), rot[:, 2]


def debias_views(
    views: Sequence[BoardView | BoardNotFound],
    board: Board,
    camera_matrix: np.ndarray,
    dist: np.ndarray,
) -> Debiased | None:
    """Views with every dot centre moved from its ellipse centre to its projected centre.

    Args:
        views: the views as measured (never already corrected ones: the bias is predicted
            from scratch every pass).
        board: the circle board (its pitch places the dots).
        camera_matrix, dist: the camera's current calibration (OpenCV K, k1 k2 p1 p2 k3).

    Returns None when the views carry no dot sizes (nothing is corrected then).
    """
    found = [v for v in views if isinstance(v, BoardView)]
    if not found or any(v.semi_major_px is None for v in found):
        return None
    k = np.asarray(camera_matrix, np.float64)
    d = np.asarray(dist, np.float64)
    geometry = [_pose(v, board, k, d) for v in found]
    ratios = []
    for seen, (pts, normal) in zip(found, geometry, strict=True):
        unit = distorted_images_px(k, d, pts, np.tile(normal, (len(pts), 1)), 1.0)[1][:, 0]
        assert seen.semi_major_px is not None
        ratios.append(seen.semi_major_px / unit)
    radius = float(np.median(np.concatenate(ratios)))
    out: list[BoardView | BoardNotFound] = []
    lengths = []
    it = iter(geometry)
    for v in views:
        if not isinstance(v, BoardView):
            out.append(v)
            continue
        pts, normal = next(it)
        bias = centre_bias_px(k, pts, np.tile(normal, (len(pts), 1)), radius, d)
        lengths.append(np.linalg.norm(bias, axis=1))
        out.append(replace(v, image_px=v.image_px - bias))
    return Debiased(out, radius, np.concatenate(lengths))
