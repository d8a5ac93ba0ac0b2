"""Conformance decision on a flatness tolerance: PASS, FAIL or NOT PROVEN, by a named rule.

Flatness has one specification limit, the tolerance T (the zone cannot be negative). The
measurand's estimate y comes with a 95 % coverage interval [y - U-, y + U+] (asymmetric: see
ivmp_core.flatness.coverage_interval), each end known to a Monte Carlo standard error se.

Rules (`report.decision_rule`):

- `iso14253-1` (default): ISO 14253-1 (decision rules for verifying conformance): the
  uncertainty counts against whoever claims the result. The acceptance zone is the tolerance
  reduced by the expanded uncertainty, [0, T - U+]; the rejection zone starts at T + U-.
  PASS only when the estimate lies in the acceptance zone, i.e. the whole interval is within
  the tolerance; FAIL only when the whole interval lies above it; otherwise NOT PROVEN. The
  interval ends are first widened by 2 se (their Monte Carlo standard error), so that a lucky
  set of draws cannot turn NOT PROVEN into PASS. An interval as wide as the tolerance leaves
  no acceptance zone: NOT PROVEN whatever the estimate.
- `simple-acceptance`: PASS when the estimate is within the tolerance, else FAIL, ignoring the
  uncertainty. It does NOT guard against a wrong PASS: an estimate just below the limit passes
  with up to a 50 % probability that the panel is out of tolerance. Offered (and labelled so on
  the report) because some purchase agreements specify it; never the default.

Without an interval (no covariance or sigmas) the ISO rule cannot decide: NOT PROVEN, saying why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from ivmp_core.errors import InputError

DecisionRule = Literal["iso14253-1", "simple-acceptance"]
Verdict = Literal["PASS", "FAIL", "NOT PROVEN"]

RULE_TEXT: dict[str, str] = {
    "iso14253-1": (
        "ISO 14253-1: acceptance zone = tolerance reduced by the expanded uncertainty U (95 %),"
        " interval ends widened by 2 Monte Carlo standard errors; PASS only with the whole"
        " interval inside the tolerance, FAIL only with it wholly above, else NOT PROVEN"
    ),
    "simple-acceptance": (
        "simple acceptance: the estimate against the tolerance, uncertainty ignored; does NOT"
        " guard against a wrong PASS (up to 50 % risk at the limit)"
    ),
}
# Monte Carlo standard errors added to the interval ends before the ISO rule compares them.
SE_FACTOR = 2.0


@dataclass(frozen=True)
class Conformance:
    """The decision: verdict word, the rule's name and one sentence of reason."""

    verdict: Verdict
    decision_rule: DecisionRule
    reason: str


def check_tolerance(tolerance_mm: float | str) -> float:
    """The tolerance as a float; InputError unless finite and > 0."""
    try:
        t = float(tolerance_mm)
    except (TypeError, ValueError):
        t = math.nan
    if not math.isfinite(t) or t <= 0.0:
        raise InputError(f"tolerance must be a finite number of mm > 0; got {tolerance_mm!r}")
    return t


def decide_conformance(
    tolerance_mm: float,
    estimate_mm: float,
    interval_mm: tuple[float, float] | None,
    se_mm: tuple[float, float] = (0.0, 0.0),
    rule: DecisionRule = "iso14253-1",
    no_interval_reason: str = "its uncertainty was not evaluated",
) -> Conformance:
    """PASS, FAIL or NOT PROVEN for `estimate_mm` against the tolerance by `rule`.

    Args:
        tolerance_mm: T, mm (finite, > 0).
        estimate_mm: the measurand's estimate (the bias-corrected flatness), mm.
        interval_mm: (low, high) 95 % coverage interval, mm, or None when not evaluated.
        se_mm: Monte Carlo standard errors of (low, high), mm (inf: unknown).
        rule: a key of RULE_TEXT.
        no_interval_reason: why there is no interval, for the NOT PROVEN sentence.
    """
    t = check_tolerance(tolerance_mm)
    if rule not in RULE_TEXT:
        raise InputError(f"decision rule {rule!r} unknown; use one of {', '.join(RULE_TEXT)}")
    y = float(estimate_mm)
    if rule == "simple-acceptance":
        ok = y <= t
        word: Verdict = "PASS" if ok else "FAIL"
        return Conformance(
            word,
            rule,
            f"estimate {y:.4f} mm is {'within' if ok else 'above'} the tolerance {t:.4f} mm"
            " (simple acceptance: the uncertainty is not taken into account).",
        )
    if interval_mm is None:
        return Conformance(
            "NOT PROVEN",
            rule,
            f"estimate {y:.4f} mm against the tolerance {t:.4f} mm, but {no_interval_reason}:"
            " conformance is not proven either way.",
        )
    lo, hi = (float(v) for v in interval_mm)
    if not (math.isfinite(se_mm[0]) and math.isfinite(se_mm[1])):
        return Conformance(
            "NOT PROVEN",
            rule,
            f"the 95 % interval [{lo:.4f}, {hi:.4f}] mm comes from too few Monte Carlo draws to"
            " know its ends' standard error (at least 500 are needed): not decided.",
        )
    lo_eff = lo - SE_FACTOR * float(se_mm[0])
    hi_eff = hi + SE_FACTOR * float(se_mm[1])
    mc = "" if se_mm == (0.0, 0.0) else f" (+2 MC standard errors: {hi_eff:.4f})"
    if hi_eff <= t:
        limit = t - (hi_eff - y)
        return Conformance(
            "PASS",
            rule,
            f"the 95 % interval{mc} is within the tolerance {t:.4f} mm; acceptance zone"
            f" [0, {limit:.4f}] mm.",
        )
    if lo_eff > t:
        return Conformance(
            "FAIL",
            rule,
            f"the whole 95 % interval [{lo:.4f}, {hi:.4f}] mm lies above the tolerance {t:.4f} mm.",
        )
    why = (
        "the interval is as wide as the tolerance, so no acceptance zone is left"
        if hi_eff - y >= t
        else "neither conformance nor non-conformance is proven"
    )
    return Conformance(
        "NOT PROVEN",
        rule,
        f"the tolerance {t:.4f} mm lies inside the 95 % interval [{lo:.4f}, {hi:.4f}] mm{mc}:"
        f" {why}.",
    )
