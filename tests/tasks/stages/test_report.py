"""Report content: the verdict rule, the simulation check against known errors, the page."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
from tasks.reporting.content import NOT_VALIDATED, decide, simulation_check
from tasks.reporting.figures import plane_axes
from tasks.reporting.verdict import headline_figure, unit_of


@pytest.mark.parametrize(
    ("tol", "ci", "gates", "status", "word"),
    [
        (None, (0.48, 0.52), [], "no-tolerance", None),
        (0.6, (0.48, 0.52), [], "pass", "PASS"),
        (0.45, (0.48, 0.52), [], "fail", "FAIL"),
        (0.5, (0.48, 0.52), [], "not-proven", "NOT PROVEN"),
        (0.6, None, [], "no-uncertainty", "NOT PROVEN"),
        (0.6, (0.48, 0.52), ["sigma0"], "not-valid", "NOT PROVEN"),
        (None, (0.48, 0.52), ["sigma0"], "not-valid", None),
    ],
)
def test_verdict(
    tol: float | None,
    ci: tuple[float, float] | None,
    gates: list[str],
    status: str,
    word: str | None,
) -> None:
    summary: dict[str, object] = {"flatness_mm": 0.51}
    if ci is not None:
        summary.update(flatness_estimate_mm=0.5, flatness_ci95_mm=list(ci), flatness_u_mm=0.01)
    v = decide(summary, tol, gates)
    assert (v.status, v.verdict) == (status, word), v
    if status == "no-tolerance":
        assert v.headline == "NO TOLERANCE GIVEN"
    if word is not None:
        assert v.headline == word and v.decision_rule == "iso14253-1"
    if gates:
        assert "sigma0" in v.reason
    if status == "no-uncertainty":
        assert "uncertainty was not evaluated" in v.reason


def test_verdict_uses_the_estimate_and_the_monte_carlo_error() -> None:
    # Raw figure above the tolerance, bias-corrected estimate and interval below it: PASS by the
    # interval; the same interval within 2 Monte Carlo standard errors of T: NOT PROVEN.
    summary = {
        "flatness_mm": 0.62,
        "flatness_estimate_mm": 0.5,
        "flatness_ci95_mm": [0.45, 0.56],
        "flatness_u_mm": 0.03,
        "flatness_mc_se_mm": {"ci95_low": 0.001, "ci95_high": 0.001},
    }
    assert decide(summary, 0.6, []).verdict == "PASS"
    assert decide(summary, 0.561, []).verdict == "NOT PROVEN"
    assert decide(summary, 0.561, [], "simple-acceptance").verdict == "PASS"
    # A mode whose interval is not validated proves nothing under the ISO rule.
    note = "interval not validated in this mode: it covered in 9 of 12 runs"
    v = decide(summary, 0.6, [], "iso14253-1", note)
    assert (v.verdict, v.status) == ("NOT PROVEN", "not-proven") and "9 of 12" in v.reason
    assert decide(summary, 0.6, [], "simple-acceptance", note).verdict == "PASS"
    # Quick-resolution intervals are validated since flatness v6 (issue 21: rendered seeds 91-130).
    assert "quick" not in NOT_VALIDATED


def _panel(n: int = 120, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3000, 3000, n)
    y = rng.uniform(-1000, 1000, n)
    z = 0.2 * (x / 3000) ** 2
    ids = [str(i) if i < 30 else f"t{i}" for i in range(n)]
    return pd.DataFrame({"target_id": ids, "x_mm": x, "y_mm": y, "z_mm": z})


def test_simulation_check_recovers_known_errors_in_another_datum() -> None:
    truth = _panel()
    rng = np.random.default_rng(1)
    err = rng.normal(0.0, [0.010, 0.020, 0.005], size=(len(truth), 3))
    # The measurement is in its own datum: rotated and shifted, uncoded targets relabelled.
    rot = Rotation.from_euler("xyz", [3.0, -2.0, 40.0], degrees=True).as_matrix()
    xyz = truth[["x_mm", "y_mm", "z_mm"]].to_numpy()
    meas_xyz = (xyz + err) @ rot.T + [100.0, -50.0, 7.0]
    ids = [t if not t.startswith("t") else f"u{int(t[1:]):04d}" for t in truth["target_id"]]
    order = rng.permutation(len(truth))
    points = pd.DataFrame(
        {
            "target_id": np.array(ids)[order],
            "x_mm": meas_xyz[order, 0],
            "y_mm": meas_xyz[order, 1],
            "z_mm": meas_xyz[order, 2],
            "sx_mm": 0.01,
            "sy_mm": 0.02,
            "sz_mm": 0.005,
            "panel": None,
        }
    )
    summary = {"flatness_mm": 0.2, "flatness_ci95_mm": [0.0, 1.0]}
    errors, check = simulation_check(points, truth, summary)
    assert len(errors) == len(truth)
    assert check["n_matched_by_id"] == 30 and check["n_matched_by_position"] == len(truth) - 30
    # Errors are in the measured frame: each target's own rotated error, less the mean (the
    # rigid fit takes it out); a target paired with the wrong truth would be ~100 mm off.
    e_rot = err @ rot.T
    e_rot -= e_rot.mean(axis=0)
    expect = pd.DataFrame(e_rot, index=ids, columns=["dx_mm", "dy_mm", "dz_mm"])
    got = errors.set_index("target_id").loc[ids]
    assert np.abs(got.to_numpy() - expect.to_numpy()).max() < 0.003
    rms = np.sqrt(np.mean(np.square(e_rot), axis=0))
    assert check["rmse_mm"] == pytest.approx(rms, rel=0.1)
    exact = evaluate_flatness(xyz, FlatnessParams(method="exact")).flatness_mm
    assert check["true_flatness_mm"] == pytest.approx(exact, abs=1e-12)
    assert 0.19 < exact <= np.ptp(truth["z_mm"]) + 1e-12
    assert check["ci95_covers_truth"] is True


def test_simulation_check_needs_no_match_to_say_so() -> None:
    truth = _panel()
    points = truth.assign(
        target_id=[f"x{i}" for i in range(len(truth))],
        sx_mm=np.nan,
        sy_mm=np.nan,
        sz_mm=np.nan,
        panel=None,
    )
    _, check = simulation_check(points, truth, {"flatness_mm": 0.2})
    assert check["n_matched_by_id"] == 0 and check["n_matched_by_position"] == 0
    assert check["flatness_error_mm"] is None and "0 targets in common" in check["problem"]


def test_plane_axes() -> None:
    e1, e2, xl, yl = plane_axes(np.array([0.0, 0.05, 1.0]))
    assert (xl, yl) == ("x [mm]", "y [mm]")
    e1, e2, xl, _ = plane_axes(np.array([0.0, 1.0, 1.0]) / np.sqrt(2))
    n = np.array([0.0, 1.0, 1.0]) / np.sqrt(2)
    assert abs(e1 @ n) < 1e-12 and abs(e2 @ n) < 1e-12 and abs(e1 @ e2) < 1e-12
    assert xl.startswith("along x")
    # A run of unknown scale labels its axes in units, not mm (`verdict.unit_of`).
    assert plane_axes(np.array([0.0, 0.05, 1.0]), "units")[2:] == ("x [units]", "y [units]")


def test_page_is_self_contained_and_names_what_is_missing() -> None:
    from tasks.reporting.content import ReportContent
    from tasks.reporting.html import render_page
    from tasks.stages.flatness import evaluate_points_table, flatness_tables
    from tasks.stages.report import figures

    points = _panel(60).assign(sx_mm=np.nan, sy_mm=np.nan, sz_mm=np.nan, panel=None)
    result = evaluate_points_table(points, FlatnessParams(method="exact"))
    tables = flatness_tables(points, result)
    summary = result.to_summary()
    content = ReportContent(
        title="t <&>",
        run_id="r1",
        tolerance_mm=None,
        summary=summary,
        points=points,
        deviations=tables["deviations"],
        flatness_table=tables["flatness_summary"],
        convergence=tables["convergence"],
        missing={"residuals": "no adjust stage here"},
        compare_summary={"flatness_std_mm": 0.001, "runs": [{"run_id": "a", "flatness_mm": 0.2}]},
        verdict=decide(summary, None, []),
    )
    figs = figures(content, 60)
    assert set(figs) == {"deviation_map", "deviation_histogram"}  # no sigmas, no DE-PSO
    page = render_page(content, figs, {"package": "0", "git_sha": "abc"}, 50)
    assert "http" not in page and "<script" not in page and "<link" not in page
    assert page.count("data:image/png;base64,") == 2
    assert "t &lt;&amp;&gt;" in page and "NO TOLERANCE GIVEN" in page
    assert "Not available: no adjust stage here." in page
    assert "Not available: the points carry no per-axis sigmas" in page
    assert "Not available: DE-PSO was not run" in page
    assert "<h3>runs</h3>" in page and "flatness_std_mm" in page
    assert 'id="simulation"' not in page  # not a simulated run


def test_the_report_says_when_the_calibration_uncertainty_is_absent():
    import pandas as pd

    from tasks.reporting.content import ReportContent, _note_calibration_uncertainty

    empty = pd.DataFrame()
    content = ReportContent("t", None, None, {"uncertainty": {"draws": 1000}}, *[empty] * 4)
    content.adjust_summary = {"calibration_uncertainty": "propagated"}
    _note_calibration_uncertainty(content)
    assert content.summary["uncertainty"] == {"draws": 1000}
    content.adjust_summary = {
        "calibration_uncertainty": "absent: not propagated (the rig calibration carries no "
        "covariance)"
    }
    _note_calibration_uncertainty(content)
    assert content.summary["uncertainty"]["calibration uncertainty"].startswith("absent")
    assert content.summary["uncertainty"]["draws"] == 1000


def test_headline_with_unknown_monte_carlo_error() -> None:
    # 50 fixed draws: the standard errors are unknown (None in JSON); the page still renders.
    summary = {
        "flatness_mm": 0.62,
        "flatness_estimate_mm": 0.5,
        "flatness_ci95_mm": [0.45, 0.56],
        "flatness_u_mm": 0.03,
        "flatness_draws": 50,
        "flatness_mc_se_mm": {"estimate": None, "u": None, "ci95_low": None, "ci95_high": None},
    }
    text = headline_figure(summary)
    assert "U = -0.0500 / +0.0600 mm" in text and "unknown (< 500 draws)" in text
    assert decide(summary, 5.0, []).verdict == "NOT PROVEN"


def test_a_mode_note_proves_nothing_and_no_note_decides() -> None:
    """A mode's note is kept and makes the ISO rule NOT PROVEN; without one (a plate- or
    self-calibrated single panel, validated on rendered demos) the interval decides."""
    from tasks.reporting.content import interval_note_of

    mode_note = "interval not validated in this mode"
    one_panel = pd.DataFrame({"panel": [0, 0, 0]})
    assert interval_note_of(mode_note, one_panel) == mode_note
    assert interval_note_of(None, one_panel) is None and interval_note_of(None) is None
    summary = {"flatness_mm": 0.1, "flatness_estimate_mm": 0.1, "flatness_u_mm": 0.01}
    summary["flatness_ci95_mm"] = [0.08, 0.12]
    assert decide(summary, 0.5, [], "iso14253-1", mode_note).status == "not-proven"
    assert decide(summary, 0.5, [], "iso14253-1", None).verdict == "PASS"


@pytest.mark.parametrize("rule", ["iso14253-1", "simple-acceptance"])
def test_an_unknown_scale_proves_nothing_whatever_the_rule(rule: str) -> None:
    """A scale-free figure (self-calibrated, no bar or known distance) passes no tolerance."""
    summary = {"flatness_mm": 0.1, "flatness_estimate_mm": 0.1, "flatness_u_mm": 0.01}
    summary["flatness_ci95_mm"] = [0.08, 0.12]
    assert decide(summary, 0.5, [], rule).verdict == "PASS"
    v = decide({**summary, "scale": "unknown"}, 0.5, [], rule)
    assert (v.status, v.verdict) == ("no-scale", "NOT PROVEN") and "scale is unknown" in v.reason
    assert decide({**summary, "scale": "unknown"}, None, []).status == "no-tolerance"


def test_a_scale_free_figure_is_not_written_in_mm() -> None:
    summary = {"flatness_mm": 0.31, "flatness_estimate_mm": 0.29, "flatness_u_mm": 0.015}
    summary.update(flatness_ci95_mm=[0.26, 0.32], flatness_bias_mm=0.02)
    assert "0.2900 mm" in headline_figure(summary)
    text = headline_figure({**summary, "scale": "unknown"})
    assert " mm" not in text and "0.2900 relative units (scale unknown)" in text
    assert unit_of(summary) == "mm" and unit_of({**summary, "scale": "unknown"}) == "units"
    assert "0.3100 relative units" in headline_figure({"flatness_mm": 0.31, "scale": "unknown"})


def test_a_figure_over_several_panels_leaves_the_interval_not_validated() -> None:
    """A folded assembly's figure (points from more than one panel) is not validated (7 of 10
    covered on the folded scene's rendered quick demos); one panel, or no panel labels, is."""
    import pandas as pd

    from tasks.reporting.content import MULTI_PANEL_NOT_VALIDATED, interval_note_of

    folded = pd.DataFrame({"panel": [0, 0, 1, 2, 3]})
    assert interval_note_of(None, folded) == MULTI_PANEL_NOT_VALIDATED
    assert interval_note_of(None, pd.DataFrame({"panel": [2, 2, 2]})) is None
    assert interval_note_of(None, pd.DataFrame({"panel": [float("nan")] * 3})) is None
    assert interval_note_of(None, pd.DataFrame({"x_mm": [0.0]})) is None
    summary = {"flatness_mm": 0.1, "flatness_estimate_mm": 0.1, "flatness_u_mm": 0.01}
    summary["flatness_ci95_mm"] = [0.08, 0.12]
    verdict = decide(summary, 0.5, [], "iso14253-1", MULTI_PANEL_NOT_VALIDATED)
    assert verdict.status == "not-proven"


def test_the_mode_note_of_a_simulated_scene_of_several_panels() -> None:
    from tasks.reporting.content import MULTI_PANEL_NOT_VALIDATED, mode_note

    assert mode_note("full", 4) == MULTI_PANEL_NOT_VALIDATED
    assert mode_note("quick", 4) == MULTI_PANEL_NOT_VALIDATED
    assert mode_note("full", 1) is None and mode_note(None, None) is None


def test_a_designed_plan_with_the_plates_distortion_is_not_validated() -> None:
    """A plan designed beyond the paper's (plan.design_moves) and adjusted with the plate's
    distortion held gets the designed-plan note at either resolution, and with it a tolerance
    decision is NOT PROVEN however clear it looks; designed and self-calibrated on the job (a
    designed plan's default since plan v8) it is validated, and the paper's plan gets none."""
    from flows.inspection_config import InspectionConfig
    from ivmp_core.planning.path_plan import PlanParams
    from tasks.reporting.content import DESIGNED_PLAN_NOT_VALIDATED, decide, mode_note
    from tasks.stages.report import stage_params

    assert mode_note("full", 1, designed=True) == DESIGNED_PLAN_NOT_VALIDATED
    assert mode_note("quick", 1, designed=True) == DESIGNED_PLAN_NOT_VALIDATED
    assert mode_note(None, None, designed=True) == DESIGNED_PLAN_NOT_VALIDATED
    assert mode_note("full", 1) is None
    assert "@" not in DESIGNED_PLAN_NOT_VALIDATED  # the evidence's figures are filled in
    summary = {"flatness_mm": 0.1, "flatness_estimate_mm": 0.1, "flatness_u_mm": 0.001}
    summary["flatness_ci95_mm"] = [0.098, 0.102]
    assert decide(summary, 0.5, [], "iso14253-1", DESIGNED_PLAN_NOT_VALIDATED).status == (
        "not-proven"
    )
    designed = InspectionConfig(plan=PlanParams(design_moves=("rolled_attitude",)))
    on_the_job = designed.model_copy(
        update={"adjust": designed.adjust.model_copy(update={"refine_distortion": True})}
    )
    assert stage_params(designed.resolved(), {"run_id": "r"}).designed
    assert not stage_params(on_the_job.resolved(), {"run_id": "r"}).designed
    assert not stage_params(InspectionConfig().resolved(), {"run_id": "r"}).designed
    target = InspectionConfig(plan=PlanParams(target_flatness_u_mm=0.003)).resolved()
    assert not stage_params(target.model_copy(update={"plan": designed.plan}), {}).designed
