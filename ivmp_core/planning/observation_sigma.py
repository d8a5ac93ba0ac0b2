"""Extraction's centre precision as a function of the dot's image size and obliquity.

Used to predict a network before any image exists. The numbers are the centre covariances
extraction reports on rendered views (`observations.parquet`: the sigmas the adjustment
weights with, whose honesty per dot size is checked against the true centroids by
`bench/centring.py`: error / sigma 0.75-0.98 in every size bin), fitted on the used
observations of two rendered quick demos (seeds 1 and 2, 7482 observations; the same dot sizes
in pixels as at full resolution) and checked on seed 3 (`bench/prediction.py --sigma-model`).
Along the minor axis (px, d = minor diameter in px): 0.0227 at 4.1 px, 0.0165 at 4.6, 0.0119
at 5.25, 0.0104 at 5.75: an exponential fall with a 2.1 px decay from 0.0175 at 4.5 px; from
about 6.5 px the floor of an edge fit, whose precision grows with the square root of its edge
length, 0.009 * sqrt(6 / d) (0.0066 at 11 px, 0.0050 at 18). Along the major axis an oblique dot
is centred worse by the axis ratio to the power 0.75 (ratio 1.17 -> 1.13, 1.54 -> 1.36, 2.1 ->
1.74). The model it replaces (extraction's full-resolution RMSE of an earlier extractor,
0.030 px at 4.5 px with a 1.31 px decay, and twice as bad along the major axis from a ratio of
2) overstated the small and oblique dots' sigma 1.5-2x.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from ivmp_core.params import Params


class SigmaModel(Params):
    """Centre 1-sigma along the minor axis (px) of a dot of minor diameter d (px): the larger of
    ``small_px * exp(-(d - small_at_px) / decay_px)`` and ``floor_px * sqrt(floor_at_px / d)``;
    along the major axis times ``ratio ** major_exponent`` (ratio = major / minor axis); all
    times ``scale`` (1 = extraction's reported sigmas)."""

    small_px: float = Field(default=0.0105, gt=0.0)
    small_at_px: float = Field(default=4.5, gt=0.0)
    decay_px: float = Field(default=3.5, gt=0.0)
    floor_px: float = Field(default=0.0075, gt=0.0)
    floor_at_px: float = Field(default=6.0, gt=0.0)
    major_exponent: float = Field(default=0.75, ge=0.0, le=2.0)
    """0: as precise along the major axis as along the minor (isotropic noise)."""
    scale: float = Field(default=1.0, gt=0.0)
    constant_px: float | None = Field(default=None, gt=0.0)
    """Set: every dot this precise whatever its size (a simulation with one noise level)."""


def centre_covariance(
    semi_major_px: np.ndarray,
    semi_minor_px: np.ndarray,
    angle_deg: np.ndarray,
    model: SigmaModel | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-observation ``sigma_px`` (n,) and 2x2 centre covariance (n, 2, 2) px^2.

    Args:
        semi_major_px, semi_minor_px: (n,) ellipse semi-axes, px.
        angle_deg: (n,) major axis angle from +u towards +v, deg.
    Returns:
        sigma_px = sqrt of the mean of the two principal variances (extraction's definition).
    """
    m = model or SigmaModel()
    d = 2.0 * np.asarray(semi_minor_px, dtype=float)
    ratio = np.asarray(semi_major_px, dtype=float) / np.maximum(semi_minor_px, 1e-9)
    small = m.small_px * np.exp(-(d - m.small_at_px) / m.decay_px)
    floor = m.floor_px * np.sqrt(m.floor_at_px / np.maximum(d, 1e-9))
    s_minor = np.maximum(small, floor) if m.constant_px is None else np.full(len(d), m.constant_px)
    s_minor = s_minor * m.scale
    s_major = s_minor * np.maximum(ratio, 1.0) ** m.major_exponent
    a = np.radians(np.asarray(angle_deg, dtype=float))
    c, s = np.cos(a), np.sin(a)
    cov = np.empty((len(d), 2, 2))
    cov[:, 0, 0] = s_major**2 * c * c + s_minor**2 * s * s
    cov[:, 1, 1] = s_major**2 * s * s + s_minor**2 * c * c
    cov[:, 0, 1] = cov[:, 1, 0] = (s_major**2 - s_minor**2) * c * s
    return np.sqrt(0.5 * (s_major**2 + s_minor**2)), cov
