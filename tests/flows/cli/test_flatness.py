"""`ivmp flatness POINTS --json` with sx_mm, sy_mm, sz_mm columns (contract 10), in a subprocess."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ivmp_core.flatness.minimum_zone import minimum_zone
from tests.flows.ivmp_process import ivmp
from tests.ivmp_core.flatness.flatness_cases import deformed_panel


def _linear_u(points: np.ndarray, sigma_z: float) -> float:
    grad = np.zeros(len(points))
    for i in range(len(points)):
        up, dn = points.copy(), points.copy()
        up[i, 2] += 1e-6
        dn[i, 2] -= 1e-6
        grad[i] = (minimum_zone(up).flatness_mm - minimum_zone(dn).flatness_mm) / 2e-6
    return float(np.linalg.norm(grad) * sigma_z)


def test_flatness_json_reports_monte_carlo_uncertainty(tmp_path: Path) -> None:
    points = deformed_panel("twist", n=40, amplitude_mm=1.0, seed=2, noise_mm=0.05)
    df = pd.DataFrame(points, columns=["x", "y", "z"]).assign(sx_mm=0.0, sy_mm=0.0, sz_mm=0.002)
    path = tmp_path / "p.csv"
    df.to_csv(path, index=False)
    out = ivmp(
        "flatness",
        str(path),
        "--json",
        "--method",
        "lsq",
        "--set",
        "flatness.uncertainty.draws=200",
        "--set",
        "flatness.uncertainty.adaptive=false",
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    expected = _linear_u(points, 0.002)
    # 200 draws: the standard deviation is known to 5 %; 20 % is four times that.
    assert summary["flatness_u_mc_mm"] == pytest.approx(expected, rel=0.2)
    assert summary["flatness_u_mc_mm"] <= summary["flatness_u_mm"] < 1.2 * expected
    lo, hi = summary["flatness_ci95_mm"]
    assert lo < summary["flatness_mm"] < hi
    assert hi - lo == pytest.approx(2 * 1.96 * expected, rel=0.3)
    assert summary["uncertainty"]["source"] == "sigmas" and summary["uncertainty"]["draws"] == 200

    df.drop(columns=["sx_mm", "sy_mm", "sz_mm"]).to_csv(path, index=False)
    plain = json.loads(ivmp("flatness", str(path), "--json", "--method", "lsq").stdout)
    assert "flatness_u_mm" not in plain

    df.assign(sz_mm=-0.001).to_csv(path, index=False)
    bad = ivmp("flatness", str(path), "--json")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "sigma z of point 0" in bad.stderr


def test_flatness_tolerance_gives_verdict_and_rule(tmp_path: Path) -> None:
    points = deformed_panel("twist", n=40, amplitude_mm=1.0, seed=2, noise_mm=0.05)
    df = pd.DataFrame(points, columns=["x", "y", "z"]).assign(sx_mm=0.0, sy_mm=0.0, sz_mm=0.002)
    path = tmp_path / "p.csv"
    df.to_csv(path, index=False)
    draws = [
        "--set",
        "flatness.uncertainty.draws=500",
        "--set",
        "flatness.uncertainty.adaptive=false",
    ]
    draws += ["--method", "lsq"]
    for tol, word in (("5", "PASS"), ("0.5", "FAIL")):
        out = ivmp("flatness", str(path), "--json", "--tolerance-mm", tol, *draws)
        assert out.returncode == 0, out.stderr
        s = json.loads(out.stdout)
        assert (s["verdict"], s["decision_rule"], s["tolerance_mm"]) == (
            word,
            "iso14253-1",
            float(tol),
        )
        lo, hi = s["flatness_ci95_mm"]
        below, above = s["flatness_expanded_mm"]
        # One estimate, one U, one interval: consistent with each other.
        assert s["flatness_estimate_mm"] - below == pytest.approx(lo, abs=1e-12)
        assert s["flatness_estimate_mm"] + above == pytest.approx(hi, abs=1e-12)
    # The tolerance through the config key, with the simple rule named as such.
    out = ivmp("flatness", str(path), "--json", *draws, "--set", "report.tolerance_mm=5",
               "--set", 'report.decision_rule="simple-acceptance"')  # fmt: skip
    s = json.loads(out.stdout)
    assert s["verdict"] == "PASS" and s["decision_rule"] == "simple-acceptance"
    assert "does NOT guard against a wrong PASS" in s["decision_rule_text"]
    for bad in ("0", "-1", "nan", "inf", "abc"):
        out = ivmp("flatness", str(path), "--json", "--tolerance-mm", bad)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, (bad, out.stderr)
        assert "tolerance" in out.stderr
    out = ivmp("flatness", str(path), "--json", "--set", "report.tolerance_mm=-1")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    # Without sigma columns: NOT PROVEN, saying why (the figure is still reported).
    df.drop(columns=["sx_mm", "sy_mm", "sz_mm"]).to_csv(path, index=False)
    out = ivmp("flatness", str(path), "--json", "--tolerance-mm", "5", "--method", "lsq")
    s = json.loads(out.stdout)
    assert out.returncode == 0 and s["verdict"] == "NOT PROVEN", out.stderr
    assert "no covariance or sigmas" in s["verdict_reason"]
