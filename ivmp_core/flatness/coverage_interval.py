"""From Monte Carlo draws of a flatness figure to its estimate, u and 95 % coverage interval.

Why the estimate and the interval are bias-corrected: the minimum zone is the width of the
extreme points, so noise makes it larger on average (a max of noisy values is biased upwards),
most when many points compete for the extremes (a cylindrical bow: whole rows of targets share
the extreme height). The draws, which add a second dose of the same noise on top of the
measured points, show the effect: their mean exceeds the measured figure F by b_mc. The bias
of F itself is bias = s b_mc, where s depends on how the bias grows with the noise's standard
deviation sigma (the draws see noise variance 2 sigma^2 against the measurement's sigma^2):

* growth like sigma (fully competing extremes: the width of a max of noisy values) gives
  b_mc = (sqrt(2) - 1) bias, s = 1 / (sqrt(2) - 1) = 2.414 (`BIAS_SCALE_LINEAR`);
* growth like sigma^2 gives b_mc = bias, s = 1, and faster growth (separated extremes: a few
  corner or peak targets decide the zone, and the second dose of noise mostly reorders
  near-ties that the first had already decided) gives s < 1, down to 0 (`BIAS_SCALE_SEPARATED`).

Real networks lie between the two ends, and which one is not known from one measurement, so s
is taken as rectangular between them: s = 1.207 (`BIAS_SCALE`), with standard uncertainty
2.414 / (2 sqrt 3) b_mc = 0.577 of the correction. The corrected estimate is F - bias.

Measured with the estimator fed synthetic measurements drawn from stored runs' own covariances,
so that the covariance is exact (bench/flatness_estimator.py; realised bias / b_mc): 1.90-2.24
on the default bowed panel, 1.49-1.60 on waves, -0.40 to 1.12 on the folded twisted panels.
Rendered runs agree: on the held-out 8 m scene the raw minimum zone was unbiased (mean error
-0.0004 mm over 8 seeds) while b_mc was 0.012 mm. History: 2.414 alone (to flatness v5)
over-corrected every rendered set; flatness v6 took s rectangular between 1 and 2.414 (1.707),
which still over-corrected wherever the extremes are separated (estimate 0.013 mm low on the
folded scene, 0.021 mm low on the held-out one), a low estimate being the direction that can
pass a part wrongly. The wider range costs the bowed panel an estimate that errs high (0.3-0.7 u
at quick resolution, where s is ~2): the safe side, its interval still covering.

The correction carries a standard uncertainty u_bias = 0.617 bias (`U_BIAS_FRACTION`): the
scale's 0.577 and the estimate's own variation from one measurement to the next, 0.18-0.24 of
itself (bench/coverage.py: it depends on which points happen to compete), in quadrature. The
standard uncertainty `u_mm` combines the spread of the draws `u_mc_mm` with u_bias; the 95 %
interval is the reflected (basic bootstrap) interval about the corrected estimate, each side
widened in quadrature by 1.96 u_bias. GUM S1's plain probabilistically symmetric interval
[q2.5, q97.5] of the draws is reported beside it (`mc_interval_mm`): it is centred on
F + b_mc, above F, while the truth lies below F, so it under-covers whenever the bias is not
negligible against u.

Noise-dominated figures: when the corrected interval reaches 0 (the bias is as large as the
figure allows: the points cannot tell the surface from a flat one), the bias model has left the
range it was measured in, and clipping its ends at 0 could collapse the interval to [0, 0] and
pass any tolerance. Then the interval is [0, max(corrected high end, F + 2u)]: a flat surface
is compatible with the data, and so is every figure up to the measured one plus its expanded
uncertainty. The estimate is then 0 or the (positive) corrected value; `noise_dominated` says so.

Monte Carlo standard error: the draws are cut, in order, into h = min(10, M // 100) equal
groups; each group's estimate, u and interval ends are computed alone, and the standard
deviation of the group values / sqrt(h) is the standard error of the value from all M draws
(GUM S1 7.9.4's block scheme, with blocks of 100 rather than 10^4 draws: a minimum zone per
draw costs milliseconds). Below 500 draws (h < 5) the standard errors are unknown (infinite),
so such a run can never PASS. The decision rule adds 2 standard errors to the interval's ends
(ivmp_core.flatness.conformance).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ivmp_core.flatness.plane_fit import FloatArray

Method = Literal["exact", "lsq"]
# bias / b_mc when the bias grows like the noise's standard deviation, and when the extremes
# are separated (module docstring); the scale used is the middle of the two, rectangular
# between them.
BIAS_SCALE_LINEAR = 1.0 / (np.sqrt(2.0) - 1.0)
BIAS_SCALE_SEPARATED = 0.0
BIAS_SCALE = 0.5 * (BIAS_SCALE_LINEAR + BIAS_SCALE_SEPARATED)
# Standard uncertainty of the scale, as a fraction of BIAS_SCALE (rectangular, 0.577).
_SCALE_REL_U = (BIAS_SCALE_LINEAR - BIAS_SCALE_SEPARATED) / (2.0 * np.sqrt(3.0)) / BIAS_SCALE
# The bias estimate's relative variation between measurements, measured (bench/coverage.py).
_ESTIMATE_REL_SPREAD = 0.22
# u_bias / bias: the scale's uncertainty and the estimate's spread in quadrature (0.617).
U_BIAS_FRACTION = float(np.hypot(_SCALE_REL_U, _ESTIMATE_REL_SPREAD))
# Groups of draws whose spread gives the Monte Carlo standard errors (module docstring): up
# to GROUPS of at least GROUP_DRAWS each (a 2.5 % quantile of fewer is little more than the
# extreme draw); with fewer than MIN_GROUPS the standard errors are unknown (infinite).
GROUPS = 10
GROUP_DRAWS = 100
MIN_GROUPS = 5


@dataclass(frozen=True)
class FigureUncertainty:
    """Monte Carlo result for one figure (method) of one scope ('all' or a panel label).

    Attributes:
        scope, method: 'all' or the panel label; 'exact' (minimum zone) or 'lsq' (P-V).
        value_mm: the figure of the measured points (the raw minimum zone), mm.
        u_mm: standard uncertainty of the corrected estimate: u_mc_mm and u_bias_mm combined, mm.
        u_mc_mm: standard deviation of the draws (GUM S1's standard uncertainty), mm.
        u_bias_mm: standard uncertainty of the bias correction, U_BIAS_FRACTION x bias_mm, mm.
        mc_mean_mm: mean of the draws, mm.
        mc_bias_mm: mc_mean_mm - value_mm, mm.
        bias_mm: estimated noise bias of value_mm: BIAS_SCALE x max(0, mc_bias_mm), mm.
        corrected_mm: value_mm - bias_mm, clamped at 0: the measurand's estimate, mm.
        ci95_mm: (low, high) 95 % coverage interval for the true figure, mm; always contains
            corrected_mm and never collapses to a point above the data (module docstring).
        mc_interval_mm: (low, high) GUM S1 probabilistically symmetric 95 % interval of the
            draws themselves (not bias-corrected), mm.
        draws: Monte Carlo trials.
        noise_dominated: the corrected interval reached 0 and the rule for that case was used.
        se_corrected_mm, se_u_mm, se_low_mm, se_high_mm: Monte Carlo standard errors of
            corrected_mm, u_mm and the two interval ends, mm.
    """

    scope: str
    method: Method
    value_mm: float
    u_mm: float
    u_mc_mm: float
    u_bias_mm: float
    mc_mean_mm: float
    mc_bias_mm: float
    bias_mm: float
    corrected_mm: float
    ci95_mm: tuple[float, float]
    mc_interval_mm: tuple[float, float]
    draws: int
    noise_dominated: bool = False
    se_corrected_mm: float = 0.0
    se_u_mm: float = 0.0
    se_low_mm: float = 0.0
    se_high_mm: float = 0.0

    @property
    def expanded_mm(self) -> tuple[float, float]:
        """(U below, U above) the estimate: the interval is [estimate - U-, estimate + U+], mm."""
        return self.corrected_mm - self.ci95_mm[0], self.ci95_mm[1] - self.corrected_mm

    def max_se_mm(self) -> float:
        return max(self.se_corrected_mm, self.se_u_mm, self.se_low_mm, self.se_high_mm)


def _figure(scope: str, method: Method, value: float, draws: FloatArray) -> FigureUncertainty:
    """Estimate, u and interval from one set of draws (no standard errors)."""
    lo, hi = (float(q) for q in np.quantile(draws, [0.025, 0.975]))
    mean = float(draws.mean())
    mc_bias = mean - value
    bias = float(max(0.0, mc_bias) * BIAS_SCALE)
    u_bias = U_BIAS_FRACTION * bias
    u_mc = float(draws.std(ddof=1))
    u = float(np.hypot(u_mc, u_bias))
    corrected = value - bias
    low = corrected - float(np.hypot(hi - mean, 1.96 * u_bias))
    high = corrected + float(np.hypot(mean - lo, 1.96 * u_bias))
    noise_dominated = low <= 0.0
    if noise_dominated:
        low, high = 0.0, max(high, value + 2.0 * u)
    return FigureUncertainty(
        scope=scope,
        method=method,
        value_mm=value,
        u_mm=u,
        u_mc_mm=u_mc,
        u_bias_mm=float(u_bias),
        mc_mean_mm=mean,
        mc_bias_mm=mc_bias,
        bias_mm=bias,
        corrected_mm=max(0.0, corrected),
        ci95_mm=(low, high),
        mc_interval_mm=(lo, hi),
        draws=len(draws),
        noise_dominated=noise_dominated,
    )


def summarise(scope: str, method: Method, value: float, draws: FloatArray) -> FigureUncertainty:
    """The figure's estimate, u, interval and their Monte Carlo standard errors.

    Args:
        value: the figure of the measured points, mm.
        draws: (M,) the figure of each Monte Carlo draw, mm, in draw order (M >= 500 for
            standard errors; fewer gives infinite ones, so no decision rests on them).
    """
    whole = _figure(scope, method, value, draws)
    groups = min(GROUPS, len(draws) // GROUP_DRAWS)
    if groups < MIN_GROUPS:
        se: tuple[float, ...] = (np.inf,) * 4
    else:
        parts = [_figure(scope, method, value, g) for g in np.array_split(draws, groups)]
        cols = np.array([[p.corrected_mm, p.u_mm, p.ci95_mm[0], p.ci95_mm[1]] for p in parts])
        se = tuple(float(s) for s in cols.std(axis=0, ddof=1) / np.sqrt(groups))
    return replace(whole, se_corrected_mm=se[0], se_u_mm=se[1], se_low_mm=se[2], se_high_mm=se[3])
