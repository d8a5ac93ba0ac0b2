"""Extraction's centre precision as a function of the dot's image size and obliquity.

Used to predict a network before any image exists. The numbers are extraction's measured
centre errors on rendered full-resolution views (`bench/extract.py --stations 8`, README "What
extraction claims"): RMSE 0.030 px at 4-5 px minor diameter, 0.014 px at 5-6 px, <= 0.009 px
from 6 px up. Between 4.5 and 6 px the error falls exponentially (0.030 -> 0.014 over 1 px);
above, an edge fit's precision grows with the square root of its edge length, so the floor
0.009 px at 6 px falls as sqrt(6 / d). Along the ellipse's major axis an oblique dot is centred
worse: twice as badly at an axis ratio of 2-10 (`photogrammetry.network.observation_shapes`),
linearly from 1 at a round dot.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from ivmp_core.params import Params


class SigmaModel(Params):
    """Centre 1-sigma per axis (px) of a dot of minor diameter d (px): the larger of
    ``small_px * exp(-(d - small_at_px) / decay_px)`` and ``floor_px * sqrt(floor_at_px / d)``;
    along the major axis times ``1 + min(ratio - 1, 1) * (major_factor - 1)``; all times
    ``scale`` (1 = extraction's measured errors)."""

    small_px: float = Field(default=0.030, gt=0.0)
    small_at_px: float = Field(default=4.5, gt=0.0)
    decay_px: float = Field(default=1.31, gt=0.0)
    floor_px: float = Field(default=0.009, gt=0.0)
    floor_at_px: float = Field(default=6.0, gt=0.0)
    major_factor: float = Field(default=2.0, ge=1.0)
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
    s_major = s_minor * (1.0 + np.clip(ratio - 1.0, 0.0, 1.0) * (m.major_factor - 1.0))
    a = np.radians(np.asarray(angle_deg, dtype=float))
    c, s = np.cos(a), np.sin(a)
    cov = np.empty((len(d), 2, 2))
    cov[:, 0, 0] = s_major**2 * c * c + s_minor**2 * s * s
    cov[:, 1, 1] = s_major**2 * s * s + s_minor**2 * c * c
    cov[:, 0, 1] = cov[:, 1, 0] = (s_major**2 - s_minor**2) * c * s
    return np.sqrt(0.5 * (s_major**2 + s_minor**2)), cov
