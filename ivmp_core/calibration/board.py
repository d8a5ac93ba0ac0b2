"""Calibration boards: their geometry and their detection in grey images.

Two kinds:

- ``chessboard``: cols x rows *inner* corners (OpenCV's convention), found by
  `cv2.findChessboardCorners` and refined by `cv2.cornerSubPix` with a window sized from the
  corner spacing (a window reaching the next corner pulls the saddle point; OpenCV's sample
  11 px half-window is too wide for the ~30 px squares of Bouguet's 640 x 480 images, and
  raises the RMS from 0.2 to 0.4 px). `cv2.findChessboardCornersSB` is the fallback when the
  classic detector fails.
- ``circles``: a square grid of dots at `spacing_mm`. Dots are measured with the project's
  sub-pixel ellipse detector (`ivmp_core.targets.detection.detect_targets`) after estimating dot
  size and polarity, then ordered into a lattice (`ivmp_core.calibration.dot_lattice`). A plate with three
  hollow marker dots in an L (the DICe plate) defines its frame by them: it may be larger than
  the view and every dot seen is used, so cols x rows only sets the least number of dots a view
  must show (half of them). A plain grid (no markers) must be seen whole: it is found by
  `cv2.findCirclesGrid` (symmetric) and its centres replaced by the ellipse centres.

Board frame: x along the columns, y along the rows, z = 0 on the board, mm. Pixel convention:
the centre of the first (top-left) pixel is (0, 0), u to the right, v down.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from ivmp_core.calibration.dot_lattice import find_marker_frame, lattice_mask, order_dot_lattice
from ivmp_core.errors import InputError
from ivmp_core.params import Params
from ivmp_core.targets.detection import ExtractionParams, detect_targets
from ivmp_core.targets.grey_image import validate_grey_image

# findChessboardCorners is slow and no better on big frames: search on a copy of at most this
# many pixels across, refine on the original.
_SEARCH_MAX_SIDE_PX = 1600


class Board(Params):
    """A planar calibration board.

    cols, rows: inner corners (chessboard) or dots (circles) along x and y.
    spacing_mm: square side (chessboard) or dot pitch (circles).
    """

    kind: Literal["chessboard", "circles"]
    cols: int = Field(ge=3, le=1000)
    rows: int = Field(ge=3, le=1000)
    spacing_mm: float = Field(gt=0, allow_inf_nan=False)


@dataclass(frozen=True)
class BoardView:
    """The board as found in one image.

    board_ij: (n, 2) int64 board indices (column, row) of the points found; they name the same
        physical point in every view of the same board.
    image_px: (n, 2) float64 (u, v) image positions, px.
    method: which detector found it.
    semi_major_px: (n,) float64 measured semi-major axis of each dot's ellipse, px (circle
        boards; None for chessboards) -- the calibration's eccentricity correction sizes the
        dots from it.
    """

    board_ij: np.ndarray
    image_px: np.ndarray
    method: str
    semi_major_px: np.ndarray | None = None

    def object_points_mm(self, board: Board) -> np.ndarray:
        """(n, 3) float64 board-frame coordinates of the points, mm (z = 0)."""
        xy = self.board_ij.astype(np.float64) * board.spacing_mm
        return np.column_stack([xy, np.zeros(len(xy))])


@dataclass(frozen=True)
class BoardNotFound:
    """The board was not found in an image; `reason` says why in one line."""

    reason: str


def detect_board(image: np.ndarray, board: Board) -> BoardView | BoardNotFound:
    """Find `board` in a grey image.

    Args:
        image: (H, W) grey image, uint8 / uint16 / float32 / float64.
        board: the board's kind and size.

    Returns:
        A `BoardView` (image positions in px, centre of the first pixel = (0, 0)), or a
        `BoardNotFound` with the reason.

    Raises:
        InputError: the image is not a usable grey array.
    """
    grey = validate_grey_image(image)
    if board.kind == "chessboard":
        return _detect_chessboard(grey, board)
    return _detect_circles(grey, board)


def to_uint8(grey: np.ndarray) -> np.ndarray:
    """(H, W) grey of any supported dtype -> uint8 stretched over its own range (for OpenCV
    detectors that only take 8-bit)."""
    if grey.dtype == np.uint8:
        return grey
    g = grey.astype(np.float32)
    lo, hi = float(g.min()), float(g.max())
    return np.clip((g - lo) * (255.0 / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)


def _detect_chessboard(grey: np.ndarray, board: Board) -> BoardView | BoardNotFound:
    g8 = to_uint8(grey)
    size = (board.cols, board.rows)
    scale = min(1.0, _SEARCH_MAX_SIDE_PX / max(g8.shape))
    small = (
        g8
        if scale == 1.0
        else cv2.resize(g8, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    )
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(small, size, flags=flags)
    method = "findChessboardCorners+cornerSubPix"
    if found:
        # INTER_AREA maps pixel centres as u_small = (u + 0.5) * scale - 0.5.
        corners = (corners.reshape(-1, 2).astype(np.float64) + 0.5) / scale - 0.5
        half = _subpix_half_window(corners, size)
        term = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
        refined = cv2.cornerSubPix(
            grey.astype(np.float32) if grey.dtype != np.uint8 else grey,
            corners.astype(np.float32).reshape(-1, 1, 2),
            (half, half),
            (-1, -1),
            term,
        )
        pts = refined.reshape(-1, 2).astype(np.float64)
    else:
        found, corners = cv2.findChessboardCornersSB(
            small, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
        )
        if not found:
            return BoardNotFound(
                f"no {board.cols} x {board.rows} inner-corner chessboard found "
                "(findChessboardCorners and findChessboardCornersSB)"
            )
        pts = (corners.reshape(-1, 2).astype(np.float64) + 0.5) / scale - 0.5
        method = "findChessboardCornersSB"
    # OpenCV orders corners row by row, `cols` per row.
    jj, ii = np.divmod(np.arange(board.cols * board.rows), board.cols)
    return BoardView(np.column_stack([ii, jj]).astype(np.int64), pts, method)


def _subpix_half_window(corners: np.ndarray, size: tuple[int, int]) -> int:
    """cornerSubPix half-window: a fifth of the smallest corner spacing, 2..15 px, so that the
    (2h + 1) px window never reaches a neighbouring corner even on an oblique board."""
    grid = corners.reshape(size[1], size[0], 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    spacing = float(min(dx.min(), dy.min()))
    return int(np.clip(spacing // 5, 2, 15))


def _detect_circles(grey: np.ndarray, board: Board) -> BoardView | BoardNotFound:
    estimate = _dot_size_and_polarity(grey)
    if estimate is None:
        return BoardNotFound("no dots found (no compact blobs of a common size)")
    diameter, polarity = estimate
    params = ExtractionParams(
        polarity=polarity,
        code_bits=0,
        min_diameter_px=max(2.5, 0.4 * diameter),
        max_diameter_px=max(5.0, 1.8 * diameter),
    )
    dots = detect_targets(grey, params)
    if len(dots) < 5:
        return BoardNotFound(f"only {len(dots)} dots measured")
    uv = dots[["u_px", "v_px"]].to_numpy(np.float64)
    semi_major = dots["semi_major_px"].to_numpy(np.float64)
    lattice = order_dot_lattice(uv)
    frame = find_marker_frame(lattice, dots["is_donut"].to_numpy(bool), uv)
    if frame is not None:
        keep = lattice_mask(lattice)
        least = (board.cols * board.rows + 1) // 2
        if keep.sum() < least:
            return BoardNotFound(
                f"only {int(keep.sum())} dots on the marker plate's lattice (need {least}, "
                f"half of {board.cols} x {board.rows})"
            )
        return BoardView(
            frame.board_ij(lattice[keep]), uv[keep], "marker lattice", semi_major[keep]
        )
    return _plain_circle_grid(grey, board, uv, semi_major, diameter, polarity)


def _plain_circle_grid(
    grey: np.ndarray,
    board: Board,
    uv: np.ndarray,
    semi_major: np.ndarray,
    diameter: float,
    polarity: str,
) -> BoardView | BoardNotFound:
    # The grid finder's graph thresholds are in pixels and its blob pass is slow on big frames:
    # on a 29 Mpx image of a tilted plate it took ~9 s and lost the grid that it finds at
    # 1600 px. Search on a copy of at most that size; the centres come from the full-resolution
    # ellipse fits below.
    g8 = to_uint8(grey)
    scale = min(1.0, _SEARCH_MAX_SIDE_PX / max(g8.shape))
    small = (
        g8
        if scale == 1.0
        else cv2.resize(g8, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    )
    # The blob detector thresholds at fixed grey levels (50-220): stretch a dim (under-exposed)
    # plate to the full range first, on a square-root scale so that dots a tilted plate returns
    # at a quarter of the brightest one's level still reach half of it, or they fall below.
    root = np.sqrt(small.astype(np.float32))
    small = cv2.normalize(root, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    d_small = diameter * scale
    p = cv2.SimpleBlobDetector.Params()
    p.filterByColor = True
    p.blobColor = 0 if polarity == "dark" else 255
    p.filterByArea = True
    p.minArea = float(np.pi / 4 * (0.5 * d_small) ** 2)
    p.maxArea = float(np.pi / 4 * (1.8 * d_small) ** 2)
    p.filterByCircularity = False
    p.filterByConvexity = False
    p.filterByInertia = True
    p.minInertiaRatio = 0.2
    p.minDistBetweenBlobs = float(0.5 * d_small)
    found, centres = cv2.findCirclesGrid(
        small,
        (board.cols, board.rows),
        flags=cv2.CALIB_CB_SYMMETRIC_GRID,
        blobDetector=cv2.SimpleBlobDetector.create(p),
    )
    if not found:
        return BoardNotFound(
            f"no {board.cols} x {board.rows} circle grid found (no three marker dots in an L, "
            "and cv2.findCirclesGrid failed)"
        )
    # INTER_AREA maps pixel centres as u_small = (u + 0.5) * scale - 0.5.
    pts = (centres.reshape(-1, 2).astype(np.float64) + 0.5) / scale - 0.5
    # Blob centroids -> ellipse-fit centres where the detector measured the same dot; a grid
    # point without one is left out (a centroid, found on the reduced copy, is not a measurement).
    dist, idx = cKDTree(uv).query(pts)
    close = dist < 0.25 * diameter
    jj, ii = np.divmod(np.arange(board.cols * board.rows), board.cols)
    ij = np.column_stack([ii, jj]).astype(np.int64)
    return BoardView(ij[close], uv[idx[close]], "findCirclesGrid", semi_major[idx[close]])


def _dot_size_and_polarity(grey: np.ndarray) -> tuple[float, Literal["dark", "light"]] | None:
    """Typical dot diameter (px) and polarity from Otsu blobs: the polarity and size class
    (diameters within -20 % / +25 %, at least 5 blobs) holding the most blob area wins."""
    g8 = to_uint8(grey)
    scale = min(1.0, _SEARCH_MAX_SIDE_PX / max(g8.shape))
    if scale < 1.0:
        g8 = cv2.resize(g8, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    _, binary = cv2.threshold(
        cv2.GaussianBlur(g8, (3, 3), 0), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU
    )
    best: tuple[float, float, Literal["dark", "light"]] | None = None
    polarities: tuple[Literal["dark", "light"], ...] = ("dark", "light")
    for polarity in polarities:
        mask = 255 - binary if polarity == "dark" else binary
        _, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        w, h, area = stats[1:, 2], stats[1:, 3], stats[1:, 4]
        fill = area / np.maximum(w * h, 1)
        compact = (area >= 9) & (fill > 0.5) & (np.minimum(w, h) > 0.3 * np.maximum(w, h))
        compact &= (stats[1:, 0] > 0) & (stats[1:, 1] > 0)
        compact &= (stats[1:, 0] + w < mask.shape[1]) & (stats[1:, 1] + h < mask.shape[0])
        if compact.sum() < 5:
            continue
        # The size class holding the most blob area: paper grain and noise give many more
        # blobs than the board has dots, but small ones.
        d = np.sort(np.sqrt(4 / np.pi * area[compact]))
        cum = np.concatenate([[0.0], np.cumsum(d**2)])
        lo = np.searchsorted(d, 0.8 * d)
        hi = np.searchsorted(d, 1.25 * d, side="right")
        counts = hi - lo
        mass = np.where(counts >= 5, cum[hi] - cum[lo], 0.0)
        k = int(np.argmax(mass))
        if counts[k] >= 5 and (best is None or mass[k] > best[0]):
            best = (float(mass[k]), float(np.median(d[lo[k] : hi[k]])) / scale, polarity)
    if best is None:
        return None
    return best[1], best[2]


def check_board_args(kind: str, cols: int, rows: int, spacing_mm: float) -> Board:
    """`Board` from loose arguments, raising InputError (one line) instead of a pydantic error."""
    from pydantic import ValidationError

    try:
        return Board(kind=kind, cols=cols, rows=rows, spacing_mm=spacing_mm)  # type: ignore[arg-type]
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"]) or "board"
        raise InputError(f"board {where}: {err['msg']}") from None
