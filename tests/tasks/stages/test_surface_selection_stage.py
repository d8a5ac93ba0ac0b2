"""Surface selection through the adjust and flatness stages (issue 21: the forgotten scale bar)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_reconstruct_stage import Upstream, run_reconstruct, simulated_upstream

from flows.inspection_config import FlatnessConfig, InspectionConfig
from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.flatness.uncertainty import UncertaintyParams
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.simulation.scene import SceneParams
from tasks.stage import run_stage
from tasks.stages import adjust, flatness
from tasks.storage import stage_outputs
from tasks.storage.schemas import POINTS3D

FLAT = FlatnessParams(method="exact", uncertainty=UncertaintyParams(enabled=False))


def _run(up: Upstream, recon: object, bars: tuple, cfg: FlatnessConfig) -> tuple[dict, object]:
    refs = {**up.refs, "reconstruct": recon}
    params = adjust.AdjustStageParams(
        adjust=AdjustParams(), scale_bars=bars, surface=cfg.selection()
    )
    adj = run_stage(up.store, adjust.SPEC, params, refs, adjust._compute).ref
    flat = run_stage(up.store, flatness.SPEC, FLAT, {"adjust": adj}, flatness._compute).ref
    return json.loads((Path(flat.dir) / "summary.json").read_text()), adj


@pytest.fixture(scope="module")
def default_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Upstream, object]:
    """The default scene (10 m x 2.5 m, 191 targets, +-1 mm bow, two bars 12 mm off the panel)
    at observation level: the case of issue 21 without rendering."""
    up = simulated_upstream(tmp_path_factory.mktemp("store"), seed=3, scene_params=SceneParams())
    return up, run_reconstruct(up)


def test_a_forgotten_scale_bar_does_not_enter_the_flatness(
    default_scene: tuple[Upstream, object],
) -> None:
    up, recon = default_scene
    bars = InspectionConfig(scene=up.scene.params).scale_bars()
    assert len(bars) == 2
    both, _ = _run(up, recon, bars, FlatnessConfig())
    one, adj = _run(up, recon, bars[:1], FlatnessConfig())
    forgotten = sorted([bars[1].target_id_a, bars[1].target_id_b])
    assert one["excluded_target_ids"] == forgotten
    assert all("off the surface" in one["excluded_reasons"][t] for t in forgotten)
    assert both["excluded_target_ids"] == []
    # The true flatness of the panel targets is about 1 mm; with the bar ends it was 12 mm.
    assert both["flatness_mm"] == pytest.approx(one["flatness_mm"], abs=0.02)
    assert 0.9 < one["flatness_mm"] < 1.2
    points = up.store.read_table(adj, POINTS3D)
    off = set(points.loc[~points["on_surface"], "target_id"])
    assert off == set(forgotten)
    # Without the selection the regression shows (the bar ends 12 mm off the panel).
    no_sel = FlatnessConfig.model_validate({"surface": {"select": False}})
    raw, _ = _run(up, recon, bars[:1], no_sel)
    assert raw["flatness_mm"] > 10.0 and raw["excluded_target_ids"] == []


def test_overrides_reach_points3d(default_scene: tuple[Upstream, object]) -> None:
    up, recon = default_scene
    bars = InspectionConfig(scene=up.scene.params).scale_bars()
    forgotten = bars[1].target_id_a
    cfg = FlatnessConfig.model_validate({"include": [int(forgotten)], "exclude": ["1"]})
    summary, adj = _run(up, recon, bars[:1], cfg)
    assert forgotten not in summary["excluded_target_ids"]
    assert summary["excluded_reasons"]["1"] == "flatness.exclude"
    points = up.store.read_table(adj, POINTS3D)
    on = dict(zip(points["target_id"], points["on_surface"], strict=True))
    assert on[forgotten] and not on["1"]
    assert summary["n_points"] == int(np.sum(points["on_surface"]))


def test_report_shows_the_excluded_targets_on_a_map() -> None:
    from tasks.reporting.content import ReportContent, decide
    from tasks.reporting.html import render_page
    from tasks.stages.flatness import evaluate_points_table, flatness_tables
    from tasks.stages.report import figures

    rng = np.random.default_rng(0)
    n = 40
    xy = rng.uniform(0, 1000, (n, 2))
    all_points = pd.DataFrame(
        {
            "target_id": [str(i + 1) for i in range(n)],
            "x_mm": xy[:, 0],
            "y_mm": xy[:, 1],
            "z_mm": rng.normal(0, 0.1, n) + np.r_[np.zeros(n - 1), 200.0],
            "sx_mm": np.nan,
            "sy_mm": np.nan,
            "sz_mm": np.nan,
            "panel": None,
            "on_surface": np.r_[np.ones(n - 1, bool), False],
        }
    )
    points = stage_outputs.surface_points(all_points)
    result = evaluate_points_table(points, FLAT)
    tables = flatness_tables(points, result)
    summary = {
        **result.to_summary(),
        "excluded_target_ids": ["40"],
        "excluded_reasons": {"40": "off the surface: +200.00 mm"},
    }
    content = ReportContent(
        title="t",
        run_id="r1",
        tolerance_mm=None,
        summary=summary,
        points=points,
        deviations=tables["deviations"],
        flatness_table=tables["flatness_summary"],
        convergence=tables["convergence"],
        verdict=decide(summary, None, []),
        all_points=all_points,
    )
    figs = figures(content, 50)
    assert "excluded_map" in figs and "deviation_map" in figs
    page = render_page(content, figs, {"package": "0", "git_sha": "abc"}, 50)
    assert 'id="excluded"' in page and 'id="fig-excluded_map"' in page
    assert "off the surface: +200.00 mm" in page
    assert "Scale unknown" not in page
    content.summary["scale"] = "unknown"
    assert "Scale unknown" in render_page(content, figs, {"package": "0", "git_sha": "a"}, 50)


def test_unknown_scale_is_said_and_known_distances_fix_it(tmp_path: Path) -> None:
    from test_reconstruct_stage import SMALL

    from tasks.storage.schemas import QA

    up = simulated_upstream(tmp_path / "store", seed=5, scene_params=SMALL)
    recon = run_reconstruct(up)
    refs = {**up.refs, "reconstruct": recon}
    free = AdjustParams(refine_sensor_from_rig=True)

    def run(specs: tuple) -> tuple[dict, object]:
        p = adjust.AdjustStageParams(adjust=free, scale_bars=specs)
        ref = run_stage(up.store, adjust.SPEC, p, refs, adjust._compute).ref
        return json.loads((Path(ref.dir) / "adjust_summary.json").read_text()), ref

    summary, ref = run(())
    assert summary["scale"] == "unknown"
    # The unit is stated, not drifted: the refined baseline keeps the input rig's length (here
    # the plate calibration's), whatever the solver's other parameters, or takes a given one.
    from tasks.storage.stage_outputs import adjust_inputs

    def baseline(s: dict) -> float:
        return float(np.linalg.norm(s["rig_used"]["t_mm"]))

    nominal = float(np.linalg.norm(adjust_inputs(up.store, refs).rig.t_mm))
    assert baseline(summary) == pytest.approx(nominal, rel=1e-9)
    assert "units that make the rig baseline" in summary["scale_source"]
    free = AdjustParams(refine_sensor_from_rig=True, loss="cauchy", reject_k=4.0)
    other, _ = run(())
    assert baseline(other) == pytest.approx(nominal, rel=1e-9)
    free = AdjustParams(refine_sensor_from_rig=True, scale_free_baseline_mm=500.0)
    half, half_ref = run(())
    assert baseline(half) == pytest.approx(500.0, rel=1e-9)
    p_full = up.store.read_table(ref, POINTS3D).set_index("target_id")[["x_mm", "y_mm", "z_mm"]]
    p_half = up.store.read_table(half_ref, POINTS3D).set_index("target_id")[
        ["x_mm", "y_mm", "z_mm"]
    ]
    spread = float(np.linalg.norm(p_full - p_full.mean(), axis=1).mean())
    spread_half = float(np.linalg.norm(p_half - p_half.mean(), axis=1).mean())
    assert spread_half / spread == pytest.approx(500.0 / nominal, rel=1e-6)
    free = AdjustParams(refine_sensor_from_rig=True)
    qa = up.store.read_table(ref, QA)
    gate = qa[qa["gate"] == "scale"]
    assert (
        len(gate) == 1
        and bool(gate["passed"].iloc[0])
        and "scale unknown" in gate["detail"].iloc[0]
    )
    assert "scale_bars" not in set(qa["gate"]) and "scale_from_bars_ppm" not in set(qa["gate"])
    flat = run_stage(up.store, flatness.SPEC, FLAT, {"adjust": ref}, flatness._compute).ref
    assert json.loads((Path(flat.dir) / "summary.json").read_text())["scale"] == "unknown"

    # Two known distances between panel targets (a tape or a tracker; here from the truth).
    truth = dict(zip(up.scene.target_id.astype(str), up.scene.centre_mm, strict=True))
    coded_panel = (up.scene.kind == "panel") & (up.scene.code_id > 0)
    panel = [str(t) for t in up.scene.target_id[coded_panel]]
    pairs = [(panel[0], panel[-1]), (panel[1], panel[-2])]
    cfg = InspectionConfig.model_validate(
        {
            "scene": SMALL.model_dump(),
            "adjust": {
                "scale_bars": [],
                "scale_distances": [
                    [int(a), int(b), float(np.linalg.norm(truth[a] - truth[b])), 0.005]
                    for a, b in pairs
                ],
            },
        }
    )
    specs = cfg.scale_bars()
    assert [s.kind for s in specs] == ["distance", "distance"]
    summary, ref = run(specs)
    assert summary["scale"] == "distances"
    points = up.store.read_table(ref, POINTS3D)
    assert {a for p in pairs for a in p} <= set(points["target_id"])  # ends stay surface targets
    xyz = dict(zip(points["target_id"], points[["x_mm", "y_mm", "z_mm"]].to_numpy(), strict=True))
    for a, b in pairs:
        d, d_true = np.linalg.norm(xyz[a] - xyz[b]), np.linalg.norm(truth[a] - truth[b])
        assert abs(d - d_true) < 0.05, (a, b, d, d_true)
    # Unscaled (unknown) the same network is off by the drift of the refined baseline.
    assert abs(summary["scale_factor"] - 1.0) > 1e-7
