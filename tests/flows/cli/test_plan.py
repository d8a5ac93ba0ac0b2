"""`ivmp plan` (contract 15): the JSON keys, and one line with exit 2 on bad input."""

from __future__ import annotations

import json

import pytest

from flows.cli import main


def test_plan_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_stations"] == 24 and out["n_images"] == 48  # the paper's plan
    assert 0.001 < out["predicted_flatness_u_mm"] < 0.05
    assert sum(out["campaign_breakdown_s"].values()) == pytest.approx(out["predicted_campaign_s"])
    assert "target_flatness_u_mm" not in out and out["design_moves"] == []
    assert out["calibration_mode"] == "campaign"


def test_plan_self_calibration(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "--set", "calibrate.mode=self"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first == "24 stations, 48 images, 0 plate views (calibration: self)"


@pytest.mark.parametrize(
    "argv, words",
    [
        (["plan", "--target-u-mm", "0"], "positive"),
        (["plan", "--target-u-mm", "-1"], "positive"),
        (["plan", "--set", "calibrate.views.n_views=0"], "n_views"),
    ],
)
def test_plan_bad_input(argv: list[str], words: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1
