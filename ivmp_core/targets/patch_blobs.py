"""The blobs of one candidate's full-resolution patch, and where their outline edges may lie.

Called by `ivmp_core.targets.measurement.measure_candidate`: the coarse candidate search can
merge a small dot with its code ring or a neighbour; thresholding the patch half-way between its
background and its extreme and labelling it separates them again.
Pixel convention: the centre of the first pixel is (0, 0), u right, v down.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PatchBlob:
    """A full-resolution blob inside a patch: label mask, centroid (patch px), bbox."""

    mask: np.ndarray
    u_px: float
    v_px: float
    box: tuple[int, int, int, int]


def _order_statistics(
    patch: np.ndarray, flat: np.ndarray, ks: tuple[int, int], counts: np.ndarray | None
) -> dict[int, float]:
    """The ``ks``-th smallest values of ``flat``; from the 256-bin histogram ``counts`` of an
    8-bit patch when given (the same values as a partition, several times cheaper: this runs
    for every candidate, and most candidates on a textured frame are no target)."""
    if counts is None:
        ordered = np.partition(flat, (min(ks), max(ks)))
        return {k: float(ordered[k]) for k in ks}
    cum = np.cumsum(counts)
    return {k: float(np.searchsorted(cum, k + 1)) for k in ks}


def patch_blobs(
    patch: np.ndarray,
    polarity: str,
    min_area: float,
    faint: float,
    texture_ratio: float,
    min_size: float = 0.0,
    counts: np.ndarray | None = None,
) -> list[PatchBlob] | None:
    """Blobs of the patch thresholded half-way between its background and its extreme.

    None, before any labelling, when the extreme is less than ``faint`` and less than
    ``texture_ratio`` x the spread (1.2533 x mean absolute deviation) of the pixels on the
    background side of the threshold: a faint bump on texture.

    The coarse candidate search can merge a small dot with its code ring or a neighbour; this
    full-resolution split separates them. Blobs touching the patch border (pieces of the
    ring, of neighbours, or targets cut by the image border) are left out. ``counts``: the
    histogram of an 8-bit patch (`_order_statistics`), or None.
    """
    # The target covers at most ~30 % of its padded patch, so the 10th percentile is the
    # background even where a code ring fills most of the patch border.
    flat = patch.ravel()
    n_px = flat.size
    if polarity == "light":
        k_bg, k_top = int(0.10 * (n_px - 1)), int(0.995 * (n_px - 1))
    else:
        k_bg, k_top = int(0.90 * (n_px - 1)), int(0.005 * (n_px - 1))
    ordered = _order_statistics(patch, flat, (k_bg, k_top), counts)
    mid = 0.5 * (float(ordered[k_bg]) + float(ordered[k_top]))
    mask = patch > mid if polarity == "light" else patch < mid
    peak = abs(float(ordered[k_top]) - float(ordered[k_bg]))
    if peak < faint:
        rest = flat[~mask.ravel()]
        spread = 1.2533 * float(np.mean(np.abs(rest - ordered[k_bg]))) if rest.size else 0.0
        if peak < texture_ratio * spread:
            return None
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8
    )
    ph, pw = patch.shape
    # Filter the components with array operations: on textured patches (carbon fibre under a
    # flash) there are hundreds of specks per patch, and a Python loop over them all cost
    # more than measuring the targets.
    sx, sy, sw, sh, sa = stats[1:].T
    keep = (sa >= min_area) & (sx > 0) & (sy > 0) & (sx + sw < pw) & (sy + sh < ph)
    keep &= np.maximum(sw, sh) >= min_size
    blobs = []
    for i in np.flatnonzero(keep) + 1:
        x, y, bw, bh = (int(v) for v in stats[i, :4])
        blobs.append(
            PatchBlob(labels == i, float(centroids[i, 0]), float(centroids[i, 1]), (x, y, bw, bh))
        )
    return blobs


_DILATE = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))


def edge_zone(blob: PatchBlob) -> np.ndarray:
    """Where the blob's outline edges may lie: the blob dilated 2 px; for a large blob
    (> 40 px across) without its holes and deep interior, so that what is printed on a large
    disc (dots of the other polarity) does not feed the disc's ellipse fit."""
    mask = blob.mask.astype(np.uint8)
    near = cv2.dilate(mask, _DILATE)
    side = min(blob.box[2], blob.box[3])
    if side <= 40:
        return near
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = cv2.drawContours(np.zeros_like(mask), contours, -1, 1, -1)
    k = int(0.1 * side) | 1
    core = cv2.erode(filled, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    near[core > 0] = 0
    return near
