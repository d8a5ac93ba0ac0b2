"""Board detection on rendered images with known corner / dot positions.

A board texture is warped by a known homography (texture px -> image px) at 4x resolution and
area-averaged down, so the truth is exact in the pixel convention (centre of the first pixel =
(0, 0)): a texture pixel p covers [p - 0.5, p + 0.5].
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from ivmp_core.calibration.board import Board, BoardNotFound, BoardView, detect_board

_SS = 4  # supersampling factor


def _homography(
    size: tuple[int, int],
    tex_size: tuple[int, int],
    tilt_deg: tuple[float, float, float],
    fill: float,
    shift: tuple[float, float] = (0, 0),
) -> np.ndarray:
    """Texture px -> image px: the texture as a plane seen by a pinhole camera (f = image
    width), tilted by `tilt_deg` (about x, y, z), its width covering `fill` of the image."""
    w, h = size
    f = float(w)
    k = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    r = cv2.Rodrigues(np.radians(np.asarray(tilt_deg, float)))[0]
    z = f * tex_size[0] / (fill * w)
    centre = np.array([(tex_size[0] - 1) / 2, (tex_size[1] - 1) / 2, 0.0])
    t = np.array([shift[0] * z / f, shift[1] * z / f, z]) - r @ centre
    hmg = k @ np.column_stack([r[:, 0], r[:, 1], t])
    return hmg / hmg[2, 2]


def _warp(
    texture: np.ndarray, hmg: np.ndarray, size: tuple[int, int], noise: float, seed: int
) -> np.ndarray:
    w, h = size
    up = np.array([[_SS, 0, (_SS - 1) / 2], [0, _SS, (_SS - 1) / 2], [0, 0, 1]])
    hi = cv2.warpPerspective(
        texture.astype(np.float32),
        up @ hmg,
        (w * _SS, h * _SS),
        flags=cv2.INTER_LINEAR,
        borderValue=140.0,
    )
    hi = cv2.GaussianBlur(hi, (0, 0), 0.6 * _SS)
    lo = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA)
    lo = np.asarray(lo, np.float32) + np.random.default_rng(seed).normal(0, noise, lo.shape)
    return np.clip(lo, 0, 255).astype(np.uint8)


def _apply(hmg: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.column_stack([pts, np.ones(len(pts))]) @ hmg.T
    return p[:, :2] / p[:, 2:]


def chessboard_image(
    size: tuple[int, int] = (640, 480),
    tilt_deg: tuple[float, float, float] = (20, -25, 10),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A 9 x 6 inner-corner chessboard (10 x 7 squares of 40 texture px, one-square margin);
    returns the image and the (54, 2) true inner corners, px."""
    sq, margin = 40, 1
    tex = np.full(((7 + 2 * margin) * sq, (10 + 2 * margin) * sq), 235.0)
    for j in range(7):
        for i in range(10):
            if (i + j) % 2 == 0:
                y0, x0 = (margin + j) * sq, (margin + i) * sq
                tex[y0 : y0 + sq, x0 : x0 + sq] = 25.0
    hmg = _homography(size, (tex.shape[1], tex.shape[0]), tilt_deg, fill=0.6)
    jj, ii = np.mgrid[1:7, 1:10]
    corners = np.column_stack([(margin + ii.ravel()) * sq - 0.5, (margin + jj.ravel()) * sq - 0.5])
    return _warp(tex, hmg, size, noise=2.0, seed=seed), _apply(hmg, corners)


def dot_plate_image(
    size: tuple[int, int] = (1000, 800),
    grid: tuple[int, int] = (12, 9),
    donuts: bool = True,
    tilt_deg: tuple[float, float, float] = (15, -20, 8),
    fill: float = 0.8,
    shift: tuple[float, float] = (0, 0),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Black dots on white, 60 texture px pitch, radius 18; with `donuts`, hollow markers at
    lattice (2, 5) (origin), (7, 5) (+x) and (2, 2) (+y, i.e. up in the texture), DICe style.

    Returns the image, the (n, 2) centres px of the dots' images (the ellipse centres, which
    is what a detector measures; the projected circle centre differs by the perspective bias),
    and their (n, 2) texture lattice indices (a, b)."""
    pitch, radius, hole = 60, 18.0, 7.0
    cols, rows = grid
    shape = ((rows + 1) * pitch, (cols + 1) * pitch)
    ab = np.array([(a, b) for b in range(rows) for a in range(cols)])
    centres = (ab + 1.0) * pitch - 0.5
    marks = {(2, 5), (7, 5), (2, 2)} if donuts else set()
    # 4 x 4 samples per texture pixel (at its sub-pixel centres), drawn dot by dot in a window
    ink = np.zeros((shape[0] * _SS, shape[1] * _SS), bool)
    half = int(radius + 2) * _SS
    for (a, b), (cu, cv) in zip(ab.tolist(), centres, strict=True):
        r0, c0 = int((cv + 0.5) * _SS) - half, int((cu + 0.5) * _SS) - half
        v, u = (np.mgrid[r0 : r0 + 2 * half, c0 : c0 + 2 * half] + 0.5) / _SS - 0.5
        d2 = (u - cu) ** 2 + (v - cv) ** 2
        dot = (d2 <= radius**2) & ~(((a, b) in marks) & (d2 <= hole**2))
        ink[r0 : r0 + 2 * half, c0 : c0 + 2 * half] |= dot
    tex_hi = np.where(ink, 20.0, 230.0).astype(np.float32)
    tex = cv2.resize(tex_hi, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    hmg = _homography(size, (shape[1], shape[0]), tilt_deg, fill, shift)
    return _warp(tex, hmg, size, noise=2.0, seed=seed), _ellipse_centres(hmg, centres, radius), ab


def _ellipse_centres(hmg: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """Centres of the images of circles (texture centre, radius) under the homography."""
    inv = np.linalg.inv(hmg)
    out = []
    for a, b in centres:
        conic = np.array([[1, 0, -a], [0, 1, -b], [-a, -b, a * a + b * b - radius**2]])
        c = inv.T @ conic @ inv
        out.append(-np.linalg.solve(c[:2, :2], c[:2, 2]))
    return np.array(out)


def _match(found: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dist, idx = cKDTree(truth).query(found)
    return dist, idx


def test_chessboard_corners_match_rendered_truth() -> None:
    image, truth = chessboard_image()
    view = detect_board(image, Board(kind="chessboard", cols=9, rows=6, spacing_mm=30))
    assert isinstance(view, BoardView)
    dist, idx = _match(view.image_px, truth)
    assert len(set(idx.tolist())) == 54
    assert np.sqrt(np.mean(dist**2)) < 0.08 and dist.max() < 0.15
    # board_ij is a grid: neighbours in ij are neighbours in the image
    ij = view.board_ij
    assert ij.min(0).tolist() == [0, 0] and ij.max(0).tolist() == [8, 5]


def test_chessboard_in_16_bit_image() -> None:
    image, truth = chessboard_image(seed=1)
    view = detect_board(
        image.astype(np.uint16) * 257, Board(kind="chessboard", cols=9, rows=6, spacing_mm=30)
    )
    assert isinstance(view, BoardView)
    dist, _ = _match(view.image_px, truth)
    assert np.sqrt(np.mean(dist**2)) < 0.08


def test_marker_plate_dots_are_indexed_in_the_marker_frame() -> None:
    image, truth, ab = dot_plate_image()
    view = detect_board(image, Board(kind="circles", cols=10, rows=8, spacing_mm=3.5))
    assert isinstance(view, BoardView) and view.method == "marker lattice"
    dist, idx = _match(view.image_px, truth)
    assert len(view.board_ij) == len(truth) == len(set(idx.tolist()))
    assert np.sqrt(np.mean(dist**2)) < 0.03 and dist.max() < 0.06
    # origin at lattice (2, 5), +x along a, +y towards smaller b (up in the texture)
    expected = np.column_stack([ab[idx, 0] - 2, 5 - ab[idx, 1]])
    assert np.array_equal(view.board_ij, expected)


def test_marker_plate_cut_by_the_frame_keeps_the_same_indices() -> None:
    image, truth, ab = dot_plate_image(fill=1.1, shift=(-150, 60), tilt_deg=(-12, 18, -5))
    view = detect_board(image, Board(kind="circles", cols=10, rows=8, spacing_mm=3.5))
    assert isinstance(view, BoardView)
    dist, idx = _match(view.image_px, truth)
    assert 40 <= len(view.board_ij) < len(truth)
    assert dist.max() < 0.06
    assert np.array_equal(view.board_ij, np.column_stack([ab[idx, 0] - 2, 5 - ab[idx, 1]]))


@pytest.mark.parametrize(
    ("exposure", "falloff"), [(1.0, 1.0), (0.2, 1.0), (1.0, 0.15)], ids=["plain", "dim", "falloff"]
)
def test_plain_circle_grid_goes_through_find_circles_grid(exposure: float, falloff: float) -> None:
    """Also under-exposed (the plate's light level at 20 %: below the blob detector's fixed
    grey-level thresholds unless the search copy is stretched), and as retro-reflective dots
    on a tilted plate come: light dots whose return falls to ``falloff`` of the brightest's
    across the plate."""
    image, truth, _ = dot_plate_image(size=(800, 600), grid=(7, 5), donuts=False, fill=0.7)
    if falloff < 1.0:  # light dots on a dark plate, dimmer to the left
        u = np.arange(image.shape[1], dtype=np.float32)
        across = np.clip((u - truth[:, 0].min()) / np.ptp(truth[:, 0]), 0.0, 1.0)
        ramp = (falloff + (1.0 - falloff) * across)[None, :]
        image = ((255.0 - image.astype(np.float32)) * ramp).round().astype(image.dtype)
    image = (image.astype(np.float32) * exposure).round().astype(image.dtype)
    view = detect_board(image, Board(kind="circles", cols=7, rows=5, spacing_mm=10))
    assert isinstance(view, BoardView) and view.method == "findCirclesGrid"
    dist, idx = _match(view.image_px, truth)
    assert len(set(idx.tolist())) == 35
    assert np.sqrt(np.mean(dist**2)) < 0.03 / exposure  # ellipse-fit centres, not centroids
    # Each dot's measured size travels with it (the calibration's eccentricity correction).
    assert view.semi_major_px is not None and len(view.semi_major_px) == 35
    assert np.all(view.semi_major_px > 0.6 * view.semi_major_px.max())  # tilted plate
    assert sorted(map(tuple, view.board_ij.tolist())) == [
        (i, j) for i in range(7) for j in range(5)
    ]


@pytest.mark.parametrize("kind", ["chessboard", "circles"])
def test_no_board_is_reported_with_a_reason(kind: str) -> None:
    image = np.random.default_rng(0).normal(128, 20, (240, 320)).clip(0, 255).astype(np.uint8)
    view = detect_board(image, Board(kind=kind, cols=9, rows=6, spacing_mm=30))  # type: ignore[arg-type]
    assert isinstance(view, BoardNotFound) and view.reason


def test_wrong_size_chessboard_is_not_found() -> None:
    image, _ = chessboard_image(seed=2)
    view = detect_board(image, Board(kind="chessboard", cols=10, rows=7, spacing_mm=30))
    assert isinstance(view, BoardNotFound)
