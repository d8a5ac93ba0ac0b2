"""Flatness stage tables: per-point deviations, per-panel results, summary rows, convergence."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ivmp_core.flatness.evaluation import FlatnessParams
from tasks.stages.flatness import evaluate_points_table, flatness_tables


def _two_panels(label_a: object, label_b: object) -> pd.DataFrame:
    rng = np.random.default_rng(4)
    n = 120
    x = rng.uniform(0, 2000, n)
    y = rng.uniform(0, 1000, n)
    left = x < 1000
    # Panel A spans 0.2 mm, panel B 0.6 mm and sits 1 mm higher: the whole is worse than either.
    z = np.where(left, 0.2, 0.6) * rng.uniform(0, 1, n) + np.where(left, 0.0, 1.0)
    return pd.DataFrame(
        {
            "target_id": [f"T{i}" for i in range(n)],
            "x_mm": x,
            "y_mm": y,
            "z_mm": z,
            "sx_mm": np.nan,
            "sy_mm": np.nan,
            "sz_mm": np.nan,
            "panel": np.where(left, label_a, label_b),
        }
    )


@pytest.mark.parametrize("labels", [("A", "B"), (1, 2)])
def test_per_panel_deviations_and_summary(labels: tuple[object, object]) -> None:
    points = _two_panels(*labels)
    result = evaluate_points_table(points, FlatnessParams(method="all"))
    tables = flatness_tables(points, result)
    dev, summary = tables["deviations"], tables["flatness_summary"]
    assert dev["dev_mm"].max() - dev["dev_mm"].min() == pytest.approx(result.flatness_mm, abs=1e-12)
    for label in labels:
        sub = dev[points["panel"] == label]["panel_dev_mm"]
        assert not sub.isna().any()
        row = summary[(summary["scope"] == str(label)) & (summary["method"] == "exact")]
        assert len(row) == 1
        assert sub.max() - sub.min() == pytest.approx(float(row["flatness_mm"].iloc[0]), abs=1e-12)
        assert float(row["flatness_mm"].iloc[0]) < result.flatness_mm
    exact_all = summary[(summary["scope"] == "all") & (summary["method"] == "exact")]
    assert float(exact_all["flatness_mm"].iloc[0]) == pytest.approx(result.flatness_mm)
    assert set(summary["method"]) == {"exact", "lp", "lsq", "de-pso"}
    assert (summary["gap_to_exact_mm"] >= -1e-9).all()
    assert dev["is_contact"].sum() >= 4
    conv = tables["convergence"]
    assert len(conv) == result.de_pso_iterations and conv["gap_to_exact_mm"].iloc[-1] < 1e-6


def _rigid_only_covariance(points: pd.DataFrame) -> np.ndarray:
    """A pure common translation of 0.1 mm (datum error): flatness must not move."""
    n = len(points)
    jac = np.tile(np.eye(3), (n, 1))
    return jac @ (0.01 * np.eye(3)) @ jac.T


def test_uncertainty_from_covariance_table_sigmas_or_none() -> None:
    from ivmp_core.errors import InputError
    from tasks.flatness_uncertainty import (
        points_uncertainty,
        summary_with_uncertainty,
        uncertainty_table,
    )
    from tasks.storage.covariance_table import covariance_to_table
    from tasks.storage.schemas import FLATNESS_UNCERTAINTY

    points = _two_panels("A", "B").iloc[:40].reset_index(drop=True)
    points["panel"] = np.where(np.arange(40) < 20, "A", "B")
    params = FlatnessParams(method="lsq", uncertainty={"draws": 60, "seed": 2, "adaptive": False})
    result = evaluate_points_table(points, params)

    assert points_uncertainty(points, params) is None  # sigma columns all NaN
    FLATNESS_UNCERTAINTY.to_arrow(uncertainty_table(None))  # an empty table is still valid

    cov = covariance_to_table(points["target_id"], _rigid_only_covariance(points))
    unc = points_uncertainty(points, params, cov)
    assert unc is not None and unc.source == "covariance"
    table = uncertainty_table(unc)
    FLATNESS_UNCERTAINTY.to_arrow(table)
    assert sorted(set(table.scope)) == ["A", "B", "all"] and len(table) == 6
    assert table.u_mm.max() < 1e-9  # common mode: no flatness uncertainty
    summary = summary_with_uncertainty(result, unc)
    assert summary["flatness_u_mm"] < 1e-9
    assert (
        summary["flatness_ci95_mm"][0]
        <= summary["flatness_mm"]
        <= summary["flatness_ci95_mm"][1] + 1e-9
    )
    assert "flatness_u_mm" in summary["per_panel"]["A"]

    sig = points.assign(sx_mm=0.002, sy_mm=0.002, sz_mm=0.002)
    unc_s = points_uncertainty(sig, params)
    assert unc_s is not None and unc_s.source == "sigmas" and unc_s.get().u_mm > 1e-4
    sig.loc[5, "sy_mm"] = np.nan
    with pytest.raises(InputError, match="'T5': sy_mm missing"):
        points_uncertainty(sig, params)
