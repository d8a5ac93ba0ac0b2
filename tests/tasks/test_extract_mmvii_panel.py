"""The extract stage on real photographs: MMVII's CERN-coded carbon panel (../shared/data).

No truth is used (the independent reference is held back): the checks are internal. Every
number decoded must name one physical target, so a number is never read twice in one image
and the decoded targets of two frames map onto each other by the panel's plane homography,
except the three raised targets, which are off the plane in every pair (parallax).
"""

from __future__ import annotations

import json

import pandas as pd
import pytest

from ivmp_core.targets.code_consistency import check_consistency
from ivmp_core.targets.detection import ExtractionParams
from tasks.extract import apply_family_choice, cross_check, extract_image_task
from tests.conftest import shared_data

RAISED = (72, 73, 74)  # off the plane in every pair of frames (measured, bench/extract_real.py)


def _run(names: list[str]) -> tuple[list[tuple[pd.DataFrame, dict]], dict, dict]:
    folder = shared_data("circ_coded_panel_mmvii", "images")
    params = ExtractionParams(code_family="auto")
    results = [extract_image_task.fn((str(folder / f"{n}_Scaled.tif"), n), params) for n in names]
    results, choice = apply_family_choice(results, "auto")
    results, report = cross_check(results)
    return results, choice.as_dict(), report


def _check(results: list[tuple[pd.DataFrame, dict]]) -> pd.DataFrame:
    obs = pd.concat([t for t, _ in results], ignore_index=True)
    for (targets, status), image in zip(results, obs["image_id"].unique(), strict=True):
        codes = targets["code_id"].dropna()
        assert not codes.duplicated().any(), f"a number read twice in {image}"
        assert status["error"] is None and status["n_coded"] == len(codes)
        assert status["n_uncoded"] == len(targets) - len(codes)
        assert status["code_family"] in ("aicon14", "cern14")
        assert isinstance(json.loads(status["rejected"]), dict)
        assert (targets["sigma_px"] > 0).all() and (targets["sigma_px"] < 0.5).all()
    return obs


def test_four_frames_decode_consistently() -> None:
    results, choice, report = _run(["043_0021", "671_0021", "043_0023", "671_0023"])
    assert "cern14" in (choice["code_family"], *choice["equivalent"])
    assert choice["consistent_decodes"]["aicon12"] < 0.2 * choice["consistent_decodes"]["cern14"]
    obs = _check(results)
    coded = obs[obs["code_id"].notna()]
    assert coded["code_id"].nunique() >= 65
    assert report["pairs"] == 6
    check = check_consistency(obs, tolerance_px=24.0)
    assert set(check.off_plane) <= set(RAISED) and check.suspect == ()
    # A number seen in one of the four frames only cannot be confirmed and loses its number
    # (here 37, decoded in 043_0023 alone; it is confirmed in the full set).
    assert len(report["demoted"]) <= 2
    on_plane = ~pd.Series(check.residual_code_id).isin(RAISED).to_numpy()
    assert float(pd.Series(check.residual_px[on_plane]).median()) < 1.5


@pytest.mark.slow
def test_all_39_frames_every_number_one_target() -> None:
    folder = shared_data("circ_coded_panel_mmvii", "images")
    names = sorted(p.name.removesuffix("_Scaled.tif") for p in folder.glob("*_Scaled.tif"))
    assert len(names) == 39
    results, choice, report = _run(names)
    obs = _check(results)
    coded = obs[obs["code_id"].notna()]
    per_number = coded.groupby("code_id")["image_id"].nunique()
    assert len(per_number) >= 73 and per_number.min() >= 10
    assert tuple(report["off_plane"]) == RAISED
    assert report["demoted"] == []
    assert sum(s["n_coded"] for _, s in results) >= 2000
