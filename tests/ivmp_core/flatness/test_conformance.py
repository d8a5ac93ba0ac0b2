"""Decision rules: ISO 14253-1 (interval against the tolerance) and simple acceptance; issue 21's
wrong PASS cases end to end from the Monte Carlo uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.flatness.conformance import check_tolerance, decide_conformance
from ivmp_core.flatness.uncertainty import (
    FigureUncertainty,
    UncertaintyParams,
    flatness_uncertainty,
)
from tests.ivmp_core.flatness.flatness_cases import deformed_panel
from tests.ivmp_core.flatness.test_uncertainty import TRUE_BOW_MM, bowed_grid


@pytest.mark.parametrize(
    ("tol", "interval", "se", "word"),
    [
        (0.6, (0.45, 0.55), (0.0, 0.0), "PASS"),
        (0.55, (0.45, 0.55), (0.0, 0.0), "PASS"),  # the end on the limit is inside
        (0.4, (0.45, 0.55), (0.0, 0.0), "FAIL"),
        (0.5, (0.45, 0.55), (0.0, 0.0), "NOT PROVEN"),
        (0.56, (0.45, 0.55), (0.0, 0.01), "NOT PROVEN"),  # within 2 standard errors of T
        (0.44, (0.45, 0.55), (0.01, 0.0), "NOT PROVEN"),
        (0.6, None, (0.0, 0.0), "NOT PROVEN"),
    ],
)
def test_iso_rule(
    tol: float, interval: tuple[float, float] | None, se: tuple[float, float], word: str
) -> None:
    c = decide_conformance(tol, 0.5, interval, se)
    assert c.verdict == word, c
    assert c.decision_rule == "iso14253-1"


def test_simple_acceptance_ignores_the_uncertainty() -> None:
    assert decide_conformance(0.5, 0.49, (0.3, 0.9), rule="simple-acceptance").verdict == "PASS"
    assert decide_conformance(0.5, 0.51, (0.3, 0.9), rule="simple-acceptance").verdict == "FAIL"
    assert decide_conformance(0.5, 0.49, (0.3, 0.9)).verdict == "NOT PROVEN"


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), "abc", None])
def test_bad_tolerance_is_one_line(bad: object) -> None:
    with pytest.raises(InputError, match="tolerance must be a finite number of mm > 0"):
        check_tolerance(bad)  # type: ignore[arg-type]
    with pytest.raises(InputError):
        decide_conformance(bad, 0.1, (0.0, 0.2))  # type: ignore[arg-type]


# 500 draws: the fewest with known Monte Carlo standard errors (fewer can never PASS).
FAST = UncertaintyParams(draws=500, seed=3, adaptive=False)


def test_bow_drowned_in_noise_never_passes_a_tiny_tolerance() -> None:
    # Issue 21: 96 points bowed 0.25 mm, sx = sy = sz = 0.1 mm, tolerance 0.01 -> it said PASS.
    # NOT PROVEN (flatness v6: the corrected interval reached 0) and FAIL (v7: its low end is
    # 0.03 mm) are both right: the truth, 0.25 mm, is far above the tolerance.
    truth = bowed_grid()
    measured = truth + np.random.default_rng(7).normal(0.0, 0.1, truth.shape)
    fig = flatness_uncertainty(measured, FAST, sigmas_mm=np.full(truth.shape, 0.1)).get()
    c = decide_conformance(0.01, fig.corrected_mm, fig.ci95_mm, (fig.se_low_mm, fig.se_high_mm))
    assert c.verdict in ("NOT PROVEN", "FAIL"), (c, fig)
    # A tolerance far above anything compatible with the data passes; the truth is in the interval.
    assert fig.ci95_mm[0] <= TRUE_BOW_MM <= fig.ci95_mm[1]
    big = decide_conformance(5.0, fig.corrected_mm, fig.ci95_mm, (fig.se_low_mm, fig.se_high_mm))
    assert big.verdict == "PASS"


def test_inflated_covariance_is_not_proven() -> None:
    # Issue 21: rig covariance inflated 1e6 x -> u ~ 50 mm, and PASS for a 1.04 mm panel at T 1.5.
    truth = bowed_grid(1.04 / TRUE_BOW_MM * 0.25)
    measured = truth + np.random.default_rng(0).normal(0.0, 0.005, truth.shape)
    cov = np.eye(3 * len(truth)) * 0.005**2 * 1e6
    fig = flatness_uncertainty(measured, FAST, covariance_mm2=cov).get()
    c = decide_conformance(1.5, fig.corrected_mm, fig.ci95_mm, (fig.se_low_mm, fig.se_high_mm))
    assert c.verdict == "NOT PROVEN", (c, fig)
    assert "no acceptance zone" in c.reason
    # The same panel measured with the honest covariance passes.
    honest = flatness_uncertainty(measured, FAST, covariance_mm2=cov * 1e-6).get()
    ok = decide_conformance(
        1.5, honest.corrected_mm, honest.ci95_mm, (honest.se_low_mm, honest.se_high_mm)
    )
    assert ok.verdict == "PASS", (ok, honest)


def test_fifty_draws_cannot_pass_where_the_default_is_not_proven() -> None:
    # Issue 21: flatness.uncertainty.draws=50 turned NOT PROVEN into PASS on the same run.
    points = deformed_panel("bow", n=40, amplitude_mm=0.2, seed=1, noise_mm=0.01)
    sig = np.full(points.shape, 0.01)

    def verdict(fig: FigureUncertainty, tol: float, se: bool = True) -> str:
        err = (fig.se_low_mm, fig.se_high_mm) if se else (0.0, 0.0)
        return decide_conformance(tol, fig.corrected_mm, fig.ci95_mm, err).verdict

    default = flatness_uncertainty(points, UncertaintyParams(seed=0), sigmas_mm=sig).get()
    assert default.draws >= 1000 and np.isfinite(default.se_high_mm)
    # A tolerance just above the default's interval, within 2 of its standard errors.
    tol = default.ci95_mm[1] + default.se_high_mm
    assert verdict(default, tol) == "NOT PROVEN"
    lucky = UncertaintyParams(draws=50, seed=0, adaptive=False)
    few = flatness_uncertainty(points, lucky, sigmas_mm=sig).get()
    assert verdict(few, tol, se=False) == "PASS"  # the luck: its ends alone would pass
    assert verdict(few, tol) == "NOT PROVEN"  # ... but their error is unknown at 50 draws
    adaptive = flatness_uncertainty(points, UncertaintyParams(draws=50, seed=0), sigmas_mm=sig)
    assert adaptive.draws > 500 and verdict(adaptive.get(), tol) != "PASS"
    assert adaptive.describe()["draws"] == adaptive.draws
