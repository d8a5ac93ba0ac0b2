"""Ordering detected dot centres into a square lattice, and the board frame its marker dots define.

A dot calibration plate is often larger than the camera's field (the DICe plate fills the frame
and runs off its edges), so `cv2.findCirclesGrid`, which wants exactly cols x rows dots, cannot
find it and could not tell which physical dot is which if it did. Here the lattice is grown
from one dot outwards, predicting each neighbour from a local affine fit of the dots already
placed (perspective and lens distortion are locally affine), so partial views and dots missing
inside the grid are fine. Three hollow "donut" dots in an L then fix the origin and the axes,
which makes the dot indices the same physical dots in every view and in both cameras.

Pixel convention: the centre of the first (top-left) pixel is (0, 0), u to the right, v down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ivmp_core.errors import InputError

_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))
_UNPLACED = np.iinfo(np.int64).min


@dataclass(frozen=True)
class MarkerFrame:
    """The board frame defined by three marker dots, in lattice index units.

    origin_ij: (2,) int, lattice index of the corner marker (board (0, 0)).
    x_ij, y_ij: (2,) int unit lattice steps of the board's +x and +y axes.
    x_length, y_length: number of lattice steps from the origin to the x and y markers.
    """

    origin_ij: np.ndarray
    x_ij: np.ndarray
    y_ij: np.ndarray
    x_length: int
    y_length: int

    def board_ij(self, lattice_ij: np.ndarray) -> np.ndarray:
        """(n, 2) int lattice indices -> (n, 2) int board indices (column along +x, row along +y)."""
        d = np.asarray(lattice_ij, dtype=np.int64) - self.origin_ij
        return np.column_stack([d @ self.x_ij, d @ self.y_ij]).astype(np.int64)


def order_dot_lattice(centres_px: np.ndarray, tolerance: float = 0.3) -> np.ndarray:
    """Give each dot centre an integer lattice index, growing the lattice from a central dot.

    Args:
        centres_px: (n, 2) float dot centres (u, v), px.
        tolerance: a dot is accepted at a predicted lattice node when it lies within this
            fraction of the local dot spacing of the prediction.

    Returns:
        (n, 2) int64 lattice indices (i, j) in an arbitrary but consistent orientation (i along
        the seed's nearest neighbour); rows of dots that do not sit on the lattice are
        (INT64_MIN, INT64_MIN). Use `lattice_mask` to select the placed dots.

    Raises:
        InputError: fewer than 5 dots, or non-finite centres.
    """
    pts = np.asarray(centres_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"dot centres must have shape (n, 2), got {pts.shape}")
    if len(pts) < 5:
        raise InputError(f"{len(pts)} dots: a lattice needs at least 5")
    if not np.all(np.isfinite(pts)):
        raise InputError("dot centres contain NaN or infinite values")
    tree = cKDTree(pts)
    # A stray blob near the middle would make a poor seed: grow from the few dots nearest the
    # centroid and keep the largest lattice.
    best = np.full((len(pts), 2), _UNPLACED, dtype=np.int64)
    for start in tree.query(pts.mean(axis=0), k=min(4, len(pts)))[1]:
        ij = _grow(pts, tree, int(start), tolerance)
        if lattice_mask(ij).sum() > lattice_mask(best).sum():
            best = ij
        if lattice_mask(best).sum() > 0.9 * len(pts):
            break
    return best


def _grow(pts: np.ndarray, tree: cKDTree, start: int, tolerance: float) -> np.ndarray:
    ij = np.full((len(pts), 2), _UNPLACED, dtype=np.int64)
    seed = _seed(pts, tree, start)
    if seed is None:
        return ij
    cells: dict[tuple[int, int], int] = {}
    for cell, idx in seed.items():
        cells[cell] = idx
        ij[idx] = cell
    while True:
        frontier = {
            (i + di, j + dj)
            for (i, j) in cells
            for di, dj in _NEIGHBOURS
            if (i + di, j + dj) not in cells
        }
        proposals = []
        for cell in frontier:
            pred = _predict(cell, cells, pts)
            if pred is not None:
                proposals.append((cell, *pred))
        # Nodes with the most placed neighbours first: their predictions are the best.
        proposals.sort(key=lambda p: -p[3])
        added = 0
        for cell, where, spacing, _support in proposals:
            dist, idx = tree.query(where)
            if dist > tolerance * spacing or ij[idx, 0] != _UNPLACED:
                continue
            cells[cell] = int(idx)
            ij[idx] = cell
            added += 1
        if not added:
            return ij


def lattice_mask(lattice_ij: np.ndarray) -> np.ndarray:
    """(n,) bool: which rows of `order_dot_lattice`'s result were placed on the lattice."""
    return np.asarray(lattice_ij)[:, 0] != _UNPLACED


def find_marker_frame(
    lattice_ij: np.ndarray, is_marker: np.ndarray, centres_px: np.ndarray
) -> MarkerFrame | None:
    """The board frame of three marker dots in an L, or None when they are not there.

    The corner marker is the origin; the longer leg is +x (DICe's plate: 5 steps to the x
    marker, 3 to the y marker). With legs of equal length +x is the one for which, in the image
    (v down), x turns to y clockwise, i.e. the board's z = x cross y faces the camera, as on a
    plate seen from its printed side.

    Args:
        lattice_ij: (n, 2) int lattice indices from `order_dot_lattice`.
        is_marker: (n,) bool, marker (hollow) dots.
        centres_px: (n, 2) float dot centres, px (only used to break a tie of leg lengths).
    """
    ok = lattice_mask(lattice_ij) & np.asarray(is_marker, dtype=bool)
    if ok.sum() != 3:
        return None
    marks = np.asarray(lattice_ij)[ok]
    uv = np.asarray(centres_px, dtype=np.float64)[ok]
    for k in range(3):
        legs = [marks[m] - marks[k] for m in range(3) if m != k]
        others = [m for m in range(3) if m != k]
        if not all((leg == 0).sum() == 1 for leg in legs) or legs[0] @ legs[1] != 0:
            continue
        lengths = [int(np.abs(leg).sum()) for leg in legs]
        order = [0, 1] if lengths[0] > lengths[1] else [1, 0]
        if lengths[0] == lengths[1]:
            du = [uv[others[m]] - uv[k] for m in (0, 1)]
            if du[0][0] * du[1][1] - du[0][1] * du[1][0] > 0:
                order = [1, 0]
        x, y = legs[order[0]], legs[order[1]]
        return MarkerFrame(
            origin_ij=marks[k].astype(np.int64),
            x_ij=(x // np.abs(x).sum()).astype(np.int64),
            y_ij=(y // np.abs(y).sum()).astype(np.int64),
            x_length=lengths[order[0]],
            y_length=lengths[order[1]],
        )
    return None


def _seed(pts: np.ndarray, tree: cKDTree, start: int) -> dict[tuple[int, int], int] | None:
    """Dot `start` with its nearest neighbour and the most nearly perpendicular next one."""
    k = min(9, len(pts))
    dists, idx = tree.query(pts[start], k=k)
    a_idx = int(idx[1])
    a = pts[a_idx] - pts[start]
    best: tuple[float, int] | None = None
    for d, m in zip(dists[2:], idx[2:], strict=True):
        if d > 1.6 * dists[1]:
            break
        v = pts[m] - pts[start]
        cos = abs(a @ v) / (np.linalg.norm(a) * np.linalg.norm(v))
        if cos < 0.5 and (best is None or cos < best[0]):
            best = (cos, int(m))
    if best is None:
        return None
    return {(0, 0): start, (1, 0): a_idx, (0, 1): best[1]}


def _predict(
    cell: tuple[int, int], cells: dict[tuple[int, int], int], pts: np.ndarray
) -> tuple[np.ndarray, float, int] | None:
    """Predicted centre of `cell` from an affine fit of placed nodes within 2 steps.

    Returns (u, v) px, the local spacing px, and the number of supporting nodes; None when
    the support is collinear.
    """
    i, j = cell
    near = [
        (c, cells[c])
        for c in ((i + di, j + dj) for di in range(-2, 3) for dj in range(-2, 3))
        if c in cells
    ]
    if len(near) < 3:
        return None
    a = np.array([[c[0], c[1], 1.0] for c, _ in near])
    if np.linalg.matrix_rank(a) < 3:
        return None
    b = pts[[m for _, m in near]]
    coef, *_ = np.linalg.lstsq(a, b, rcond=None)
    spacing = float(min(np.linalg.norm(coef[0]), np.linalg.norm(coef[1])))
    return np.array([i, j, 1.0]) @ coef, spacing, len(near)
