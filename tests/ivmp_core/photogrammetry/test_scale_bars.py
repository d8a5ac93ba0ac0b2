"""Scale-bar certificates, the TRITOP gate and the bars' similarity scale."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.scale_bars import (
    SCALE_BAR_COLUMNS,
    ScaleBarGateParams,
    ScaleBarSpec,
    bar_limit_mm,
    bar_scale_factor,
    check_bar_specs,
    evaluate_bars,
)

BARS = [
    ScaleBarSpec(bar_id=1, target_id_a="41", target_id_b="42", certified_length_mm=1000.0),
    ScaleBarSpec(bar_id=2, target_id_a="43", target_id_b="44", certified_length_mm=800.0),
]


def _ends(s1: float, s2: float) -> dict[str, np.ndarray]:
    return {
        "41": np.zeros(3),
        "42": np.array([1000.0 * s1, 0.0, 0.0]),
        "43": np.array([5.0, 5.0, 5.0]),
        "44": np.array([5.0, 5.0 + 800.0 * s2, 5.0]),
    }


def test_limit_is_tritop_acceptance() -> None:
    assert bar_limit_mm(1000.0, ScaleBarGateParams()) == pytest.approx(0.025)
    assert bar_limit_mm(2500.0, ScaleBarGateParams(offset_mm=0.0)) == pytest.approx(0.05)


def test_evaluate_pass_and_fail() -> None:
    # bar 1 off by +0.020 mm (inside 0.025), bar 2 off by +0.030 mm (outside 0.021)
    df = evaluate_bars(BARS, _ends(1.00002, 1.0 + 0.030 / 800.0))
    assert list(df.columns[: len(SCALE_BAR_COLUMNS)]) == list(SCALE_BAR_COLUMNS)
    assert df["residual_mm"].to_numpy() == pytest.approx([0.020, 0.030], abs=1e-9)
    assert df["passed"].tolist() == [True, False]
    assert "limit" in df["detail"].iloc[1]


def test_end_seen_once_fails_gate_not_crash() -> None:
    ends = _ends(1.0, 1.0)
    del ends["44"]
    df = evaluate_bars(BARS, ends, n_images={"41": 5, "42": 1, "43": 4})
    assert df["passed"].tolist() == [False, False]
    assert np.isnan(df["length_mm"]).all()
    assert "end 42 seen in 1 image" in df["detail"].iloc[0]
    assert "end 44 seen in 0 image" in df["detail"].iloc[1]


def test_scale_factor_recovers_similarity() -> None:
    s, u = bar_scale_factor(BARS, _ends(1.0 / 1.0003, 1.0 / 1.0003))
    assert s == pytest.approx(1.0003, rel=1e-12)
    assert 0 < u < 1e-5
    with pytest.raises(InputError, match="no scale bar"):
        bar_scale_factor(BARS, {"41": np.zeros(3)})


def test_spec_validation() -> None:
    with pytest.raises(ValidationError):
        ScaleBarSpec(bar_id=1, target_id_a="1", target_id_b="1", certified_length_mm=1.0)
    with pytest.raises(ValidationError):
        ScaleBarSpec(bar_id=1, target_id_a="1", target_id_b="2", certified_length_mm=float("nan"))
    with pytest.raises(InputError, match="duplicate"):
        check_bar_specs([BARS[0], BARS[0]])
