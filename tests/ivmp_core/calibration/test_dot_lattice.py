"""Dot lattice ordering and the marker frame, on synthetic point sets with known indices."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.calibration.dot_lattice import find_marker_frame, lattice_mask, order_dot_lattice
from ivmp_core.errors import InputError


def _perspective_lattice(cols: int, rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) image points of an integer lattice under a strong homography, and their (a, b)."""
    rng = np.random.default_rng(seed)
    ab = np.array([(a, b) for b in range(rows) for a in range(cols)], dtype=np.int64)
    h = np.array([[38.0, 9.0, 120.0], [-7.0, 41.0, 90.0], [0.012, -0.008, 1.0]])
    p = np.column_stack([ab, np.ones(len(ab))]) @ h.T
    uv = p[:, :2] / p[:, 2:] + rng.normal(0, 0.2, (len(ab), 2))
    return uv, ab


def _lattice_map(ij: np.ndarray, ab: np.ndarray) -> np.ndarray:
    """Integer affine map ab = M ij + o fitted on all points; asserts it is exact and that M
    is a lattice symmetry (a signed permutation)."""
    a = np.column_stack([ij, np.ones(len(ij))])
    coef, *_ = np.linalg.lstsq(a, ab.astype(float), rcond=None)
    assert np.allclose(a @ coef, ab, atol=1e-9)
    m = np.round(coef[:2].T).astype(int)
    assert sorted(np.abs(m).ravel().tolist()) == [0, 0, 1, 1] and abs(round(np.linalg.det(m))) == 1
    return m


def test_orders_a_perspective_lattice_with_holes_and_clutter() -> None:
    uv, ab = _perspective_lattice(11, 8, seed=1)
    rng = np.random.default_rng(2)
    keep = rng.random(len(uv)) > 0.1  # 10 % of the dots missing
    clutter = (
        uv[rng.choice(len(uv), 6)]
        + np.array([0.5, 0.5]) @ np.array([[38.0, -7.0], [9.0, 41.0]]) * 0.9
    )
    pts = np.vstack([uv[keep], clutter])
    ij = order_dot_lattice(pts)
    placed = lattice_mask(ij)
    assert placed[: keep.sum()].all()
    assert not placed[keep.sum() :].any()
    _lattice_map(ij[placed], ab[keep])


def test_marker_frame_origin_axes_and_tie_break() -> None:
    uv, ab = _perspective_lattice(10, 8, seed=3)
    ij = order_dot_lattice(uv)
    markers = [(2, 5), (7, 5), (2, 2)]
    is_marker = np.array([tuple(x) in markers for x in ab.tolist()])
    frame = find_marker_frame(ij, is_marker, uv)
    assert frame is not None and (frame.x_length, frame.y_length) == (5, 3)
    board = frame.board_ij(ij)
    assert np.array_equal(board, np.column_stack([ab[:, 0] - 2, 5 - ab[:, 1]]))
    # Equal legs: +x is the leg that turns clockwise (v down) onto +y, as (2,5)->(5,5), (2,2).
    is_marker = np.array([tuple(x) in [(2, 5), (5, 5), (2, 2)] for x in ab.tolist()])
    frame = find_marker_frame(ij, is_marker, uv)
    assert frame is not None
    assert np.array_equal(frame.board_ij(ij), np.column_stack([ab[:, 0] - 2, 5 - ab[:, 1]]))


def test_marker_frame_needs_three_markers_in_an_l() -> None:
    uv, ab = _perspective_lattice(10, 8, seed=4)
    ij = order_dot_lattice(uv)
    for marks in ([(2, 5), (7, 5)], [(2, 5), (7, 5), (4, 2)], [(1, 1), (2, 2), (3, 3)]):
        is_marker = np.array([tuple(x) in marks for x in ab.tolist()])
        assert find_marker_frame(ij, is_marker, uv) is None


def test_bad_input() -> None:
    with pytest.raises(InputError, match="at least 5"):
        order_dot_lattice(np.zeros((3, 2)))
    with pytest.raises(InputError, match="NaN"):
        order_dot_lattice(np.full((6, 2), np.nan))
    with pytest.raises(InputError, match="shape"):
        order_dot_lattice(np.zeros((6, 3)))
