"""Each dot's centre sigma from its own edge residuals, shrunk toward the image's noise model.

A dot's ellipse fit estimates the edge noise that moves its centre from the odd harmonics
3-9 of its edge residuals (`ivmp_core.targets.ellipse_fit`): about 8 degrees of freedom, so
the estimate alone scatters by +-50 % from dot to dot. Weighting by such a scattered variance
understates the error exactly where the estimate came out small: with 8 degrees of freedom
E[true / estimated variance] = 8 / 6, so the RMS of error / sigma is 1.15 even when every
estimate is unbiased, and the dots whose sigma came out smallest carry the largest normalised
residuals (on MMVII's real panel 21 % of the observations with sigma_px below 0.004 px were
rejected by the adjustment, against 3 % at 0.010-0.015 px).

All dots of one image share the camera's noise and blur, and an edge point's position noise
is the grey-level noise over the edge's slope: variance proportional to (edge width /
contrast)^2. So the image gives a pooled model: q = median, over the dots of about the same
size in the image, of (own per-point variance) x (contrast / edge width)^2, corrected for the
median of a chi-square, and each dot's prior variance q (edge width / contrast)^2. The dot keeps its own evidence: its
variance becomes the degrees-of-freedom-weighted mean of its own estimate and the prior
(empirical Bayes shrinkage), so a dot on texture or in a hot spot, whose own residuals are
large, keeps most of its large sigma, while a dot whose residuals came out small by chance is
no longer trusted beyond what the image supports.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.stats import chi2

from ivmp_core.targets.measurement import MeasuredTarget

MIN_POOL = 8
"""Fewer usable dots in an image than this: each keeps its own estimate."""


def pool_centre_noise(
    targets: list[MeasuredTarget], prior_dof: float, sigma_scale: float
) -> list[MeasuredTarget]:
    """``targets`` with each ``cov`` recomputed from its shrunk edge-point variance.

    ``prior_dof``: the weight (degrees of freedom) of the image's noise model against a
    dot's own estimate (0 = each dot's own estimate, as before pooling); ``sigma_scale``:
    `ExtractionParams.sigma_scale`, applied to the result as to the own estimate.
    """
    usable = [
        t
        for t in targets
        if t.cov_unit is not None and t.edge_var_dof > 0 and t.contrast > 0 and t.edge_width_px > 0
    ]
    if prior_dof <= 0 or len(usable) < MIN_POOL:
        return targets
    q = np.array([t.edge_var_px2 * (t.contrast / t.edge_width_px) ** 2 for t in usable])
    dof = float(np.median([t.edge_var_dof for t in usable]))
    # The median of a variance estimate with `dof` degrees of freedom is chi2.median(dof) /
    # dof of its mean; the median keeps dots on texture from inflating the image's model.
    level = _levels_by_size(q, np.array([t.ellipse.semi_minor_px for t in usable]))
    level *= dof / float(chi2.median(dof))
    prior = dict(zip(map(id, usable), level, strict=True))
    out = []
    for t in targets:
        if id(t) not in prior:
            out.append(t)
            continue
        var_prior = prior[id(t)] * (t.edge_width_px / t.contrast) ** 2
        var = (t.edge_var_dof * t.edge_var_px2 + prior_dof * var_prior) / (
            t.edge_var_dof + prior_dof
        )
        out.append(replace(t, cov=t.cov_unit * var * sigma_scale**2))
    return out


def _levels_by_size(q: np.ndarray, minor_px: np.ndarray) -> np.ndarray:
    """Median of ``q`` over the `MIN_POOL` x 2 dots nearest in size to each dot (by rank of
    the semi-minor axis): the noise per edge point depends on the dot's size too (on small
    dots the blur takes a larger share of the profile), so a dot is compared with dots like it."""
    order = np.argsort(minor_px, kind="stable")
    k = min(2 * MIN_POOL, q.size)
    out = np.empty(q.size)
    for rank, i in enumerate(order):
        lo = min(max(rank - k // 2, 0), q.size - k)
        out[i] = np.median(q[order[lo : lo + k]])
    return out
