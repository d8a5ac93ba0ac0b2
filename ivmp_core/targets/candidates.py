"""Candidate target regions: blobs brighter (or darker) than their neighbourhood.

Works on a block-averaged copy of the image (2x2 or more) so that a 29 Mpx frame costs tens of
milliseconds. The local background is the median of block means over a window wider than the largest
target, which removes the targets but follows illumination gradients and regions of another
grey level; unlike a local mean it is not pulled up by a dense field of targets, which would
turn the noise between them into thousands of speckle blobs, and unlike a grey opening or
closing it is not dragged to the brightest or darkest region within reach. The
difference to the background is thresholded at half the minimum target contrast, and
OpenCV's connected components give the blobs and their bounding boxes. The precise work (edges, ellipse) happens later on full
resolution patches around each blob.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Candidate:
    """A blob in full-resolution pixels: bounding box [u0, u1) x [v0, v1), centroid (u, v),
    area (px), polarity ``"light"`` (brighter than surroundings) or ``"dark"``."""

    u0: int
    v0: int
    u1: int
    v1: int
    u_px: float
    v_px: float
    area_px: float
    polarity: str
    min_blob_px: float = 0.0
    """Smallest bounding-box side of a full-resolution blob measured for this candidate: a
    coarser pass's blob (a plate, a large dot) holds smaller targets a finer pass measured."""

    @property
    def size_px(self) -> int:
        return max(self.u1 - self.u0, self.v1 - self.v0)


def estimate_noise_sigma(image: np.ndarray) -> float:
    """Robust noise sigma (grey levels) from horizontal differences of adjacent pixels.

    Uses about 256 evenly spaced rows (a few hundred thousand differences), so the cost does
    not grow with the image.
    """
    step = max(1, image.shape[0] // 256)
    rows = image[::step].astype(np.float32)
    d = np.abs(rows[:, 1:] - rows[:, :-1]).ravel()
    k = d.size // 2
    mad = float(np.partition(d, k)[k])
    # The median of |difference| of two N(0, s) values is 0.954 s; with flat backgrounds and
    # integer images the median can be 0, so fall back to the mean of the smaller differences.
    sigma = mad / 0.954
    if sigma == 0:
        k90 = int(0.9 * (d.size - 1))
        small = d[d <= np.partition(d, k90)[k90]]
        sigma = float(np.mean(small)) / 1.128 if small.size else 0.0
    return sigma


def _background(small: np.ndarray, window: float) -> np.ndarray:
    """Target-free background of ``small``, same shape and dtype.

    The median of block means over a window wider than the largest target: targets cover
    less than half of any window, so they drop out, while regions of another background
    level (a grey card on white paper) keep their own level once they fill most of the window.
    """
    step = max(1, int(window / 12))
    h, w = small.shape
    coarse = cv2.resize(
        small, (max(w // step, 1), max(h // step, 1)), interpolation=cv2.INTER_AREA
    ).astype(np.float32)
    lo, hi = float(coarse.min()), float(coarse.max())
    span = max(hi - lo, 1e-12)
    # cv2.medianBlur takes large kernels only on 8-bit images; 1/255 of the coarse range is
    # far below the candidate threshold.
    coarse8 = np.rint((coarse - lo) * (255.0 / span)).astype(np.uint8)
    k = max(3, int(window / step) | 1)
    k = min(k, (min(coarse8.shape) // 2) * 2 - 1) if min(coarse8.shape) >= 3 else 1
    med = cv2.medianBlur(coarse8, k) if k >= 3 else coarse8
    bg = cv2.blur(med.astype(np.float32) * (span / 255.0) + lo, (3, 3))
    if small.dtype != np.float32:
        bg = np.rint(bg).astype(small.dtype)
    return cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)


def _block_means(image: np.ndarray, scale: int) -> np.ndarray:
    """``image`` averaged over ``scale`` x ``scale`` blocks (shape (H // scale, W // scale)).

    OpenCV's INTER_AREA takes a generic path ~8 x slower for factors above 16 (0.1 s on a
    29 Mpx frame), so large factors go in two steps, the first a divisor up to 16."""
    h, w = image.shape
    first = next((f for f in (16, 8, 4, 2) if scale > 16 and scale % f == 0), scale)
    out = cv2.resize(image, (w // first, h // first), interpolation=cv2.INTER_AREA)
    if first != scale:
        out = cv2.resize(out, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    return out


def find_candidates(
    image: np.ndarray,
    scale: int,
    window_px: int,
    threshold: float,
    polarities: tuple[str, ...],
    min_area_px: float,
    max_size_px: float,
    min_size_px: float = 0.0,
    reduced: tuple[int, np.ndarray] | None = None,
) -> tuple[list[Candidate], int, tuple[int, np.ndarray]]:
    """Blobs of ``image`` (H, W) whose mean differs from the local mean by > ``threshold``.

    Args:
        scale: block size for the averaged copy (1 = full resolution).
        window_px: background window, full-resolution px (wider than the largest target).
        threshold: grey levels (full-resolution units).
        polarities: any of ``"light"``, ``"dark"``.
        min_area_px, max_size_px: blob area / bounding-box side limits at full resolution.
        min_size_px: smallest bounding-box side (a coarser pass skips what a finer one saw).
        reduced: (its scale, a block-mean copy of ``image``) from a finer pass, reduced
            further instead of the full image when its scale divides ``scale``.

    Returns:
        The candidates; how many blobs were larger than ``max_size_px`` (each searched for
        targets against its own level, see `_components`, but not a candidate itself); the
        (scale, block-mean copy) searched, for the next pass's ``reduced``.
    """
    h, w = image.shape
    work = image if image.dtype in (np.uint8, np.uint16, np.float32) else image.astype(np.float32)
    if reduced is not None and scale % reduced[0] == 0:
        # Block means of block means: (nearly, where W or H is not a multiple) the same as
        # from the full image, and far cheaper.
        factor = scale // reduced[0]
        small = _block_means(reduced[1], factor) if factor > 1 else reduced[1]
    else:
        small = _block_means(work, scale) if scale > 1 else work
    background = _background(small, window_px / scale)
    # Labelling costs ~7 ns per pixel: on big frames label a 2 x 2 max-pooled mask (blobs
    # closer than ~4 px may merge there; the full-resolution split in the extraction
    # separates them again).
    pool = 2 if small.size > 2_000_000 else 1
    h2, w2 = small.shape[0] // pool, small.shape[1] // pool
    levels = cv2.resize(small, (w2, h2), interpolation=cv2.INTER_AREA) if pool > 1 else small
    out: list[Candidate] = []
    oversize = [0]
    for polarity in polarities:
        # Saturating subtraction in the image's own dtype: a float copy of a 7 Mpx
        # working image costs more than the rest of the candidate search.
        diff = (
            cv2.subtract(small, background)
            if polarity == "light"
            else cv2.subtract(background, small)
        )
        mask = (diff > threshold).astype(np.uint8)
        if pool > 1:
            mask = (cv2.resize(mask * 255, (w2, h2), interpolation=cv2.INTER_AREA) > 0).astype(
                np.uint8
            )
        sign = 1.0 if polarity == "light" else -1.0
        out += _components(
            mask,
            levels,
            sign,
            threshold,
            scale * pool,
            polarity,
            (min_area_px, min_size_px, max_size_px),
            (w, h),
            oversize,
        )
    return out, oversize[0], (scale, small)


def _components(
    mask: np.ndarray,
    small: np.ndarray,
    sign: float,
    threshold: float,
    scale: int,
    polarity: str,
    limits: tuple[float, float, float],
    full_size: tuple[int, int],
    oversize: list[int],
    depth: int = 0,
) -> list[Candidate]:
    """Candidates of one mask; ``limits`` = (min area px, min size px, max size px);
    ``oversize[0]`` counts the blobs above the max size."""
    min_area_px, min_size_px, max_size_px = limits
    w, h = full_size
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out: list[Candidate] = []
    for i in range(1, n):
        x, y, bw, bh, area_blocks = (int(v) for v in stats[i])
        area = area_blocks * float(scale * scale)
        size = max(bw, bh) * scale
        if area < min_area_px or size < min_size_px:
            continue
        if size > max_size_px:
            if depth == 0:
                oversize[0] += 1
                # A whole region off the background level (a grey card on white paper, the
                # dark half of a sheet): look for targets against the region's own level.
                region = labels[y : y + bh, x : x + bw] == i
                values = small[y : y + bh, x : x + bw].astype(np.float32)
                level = float(np.median(values[region]))
                sub = (region & (sign * (values - level) > threshold)).astype(np.uint8)
                for c in _components(
                    sub,
                    values,
                    sign,
                    threshold,
                    scale,
                    polarity,
                    limits,
                    full_size,
                    oversize,
                    depth + 1,
                ):
                    out.append(
                        Candidate(
                            c.u0 + x * scale,
                            c.v0 + y * scale,
                            min(c.u1 + x * scale, w),
                            min(c.v1 + y * scale, h),
                            c.u_px + x * scale,
                            c.v_px + y * scale,
                            c.area_px,
                            polarity,
                        )
                    )
            continue
        # Map the block box back; centroids refer to block centres.
        out.append(
            Candidate(
                u0=int(x * scale),
                v0=int(y * scale),
                u1=int(min((x + bw) * scale, w)),
                v1=int(min((y + bh) * scale, h)),
                u_px=float((centroids[i, 0] + 0.5) * scale - 0.5),
                v_px=float((centroids[i, 1] + 0.5) * scale - 0.5),
                area_px=area,
                polarity=polarity,
            )
        )
    return out
