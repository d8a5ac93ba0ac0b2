"""`audit --recompute` on an adjusted run: consistent rewrites of the covariance, the residuals,
the uncertainty and the verdict are caught; adjust.compute_covariance = false is a run without
uncertainty, labelled, and NOT PROVEN."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq
import pytest
from test_adjust_stage import _bars
from test_reconstruct_stage import Upstream, run_reconstruct, simulated_upstream

from flows.audit_recompute import recompute_problems
from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from tasks.stage import run_stage
from tasks.stages import adjust, flatness, report
from tasks.stages.report import ReportParams
from tasks.storage.schemas import POINTS3D_COVARIANCE, POINTS3D_COVARIANCE_FACTOR, RESIDUALS
from tasks.storage.store import Store, sha256_file

# An observation-level inspection (reconstruct, two adjustments, report): ~20 s in all.

# 500 draws without the adaptive doubling: the fewest whose standard errors are known.
FLAT = FlatnessParams(method="lsq", uncertainty={"draws": 500, "adaptive": False})


def _inspection(up: Upstream, recon: Any, adjust_params: AdjustParams, tol: float) -> dict:
    store = up.store
    refs = {**up.refs, "reconstruct": recon}
    params = adjust.AdjustStageParams(adjust=adjust_params, scale_bars=_bars(up))
    refs["adjust"] = run_stage(store, adjust.SPEC, params, refs, adjust._compute).ref
    refs["flatness"] = run_stage(
        store, flatness.SPEC, FLAT, {"adjust": refs["adjust"]}, flatness._compute
    ).ref
    run_id = store.new_run_id()
    rp = report.ReportStageParams(report=ReportParams(tolerance_mm=tol), run_id=run_id)
    inputs = {"adjust": refs["adjust"], "flatness": refs["flatness"]}
    refs["report"] = run_stage(store, report.SPEC, rp, inputs, report._compute).ref
    stages = {k: {"key": r.key, "dir": r.dir} for k, r in refs.items()}
    record = {"run_id": run_id, "pipeline": "inspection", "status": "complete", "stages": stages}
    record["config"] = {}
    store.write_run(run_id, record)
    return record


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Store, dict, dict]:
    up = simulated_upstream(tmp_path_factory.mktemp("store"), seed=4)
    recon = run_reconstruct(up)
    full = _inspection(up, recon, AdjustParams(), 0.001)  # FAIL: any panel is flatter
    bare = _inspection(up, recon, AdjustParams(compute_covariance=False), 5.0)
    return up.store, full, bare


def _forge(store: Store, run: dict, stage: str, name: str, edit: Callable[[Any], Any]) -> None:
    """Rewrite one file of a stage and its manifest's sha256, as a forger would."""
    stage_dir = Path(store.ref_from_run(run, stage).dir)
    path = stage_dir / name
    path.chmod(0o644)
    if name.endswith(".parquet"):
        table = pq.read_table(path)
        pq.write_table(pa_table(edit(table.to_pandas()), table), path)
    else:
        path.write_text(edit(path.read_text()))
    manifest_path = stage_dir / "manifest.json"
    manifest_path.chmod(0o644)
    manifest = json.loads(manifest_path.read_text())
    manifest["files"][name] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
    manifest_path.write_text(json.dumps(manifest))


def pa_table(frame: pd.DataFrame, like: Any) -> Any:
    import pyarrow as pa

    return pa.Table.from_pandas(frame, schema=like.schema, preserve_index=False)


def _scale_covariance(t: Any) -> Any:
    """The stored factored covariance x 0.01: every mm-valued factor (point factors, coupling,
    low-rank and post terms; `photogrammetry.factored_covariance`) x 0.1."""
    mm = t.part.isin(["point_factor", "coupling", "lowrank", "post"])
    return t.assign(value=t.value.where(~mm, t.value * 0.1))


def _copy_run(store: Store, run: dict, tmp: Path) -> tuple[Store, dict]:
    """A private copy of the store, so each forgery starts from the intact run."""
    import shutil

    dst = tmp / "store"
    shutil.copytree(store.root, dst)
    copy = Store(dst)
    return copy, copy.read_run(run["run_id"])


def test_intact_run_recomputes(runs: tuple[Store, dict, dict]) -> None:
    store, full, bare = runs
    assert recompute_problems(store, full) == []
    assert recompute_problems(store, bare) == []


@pytest.mark.parametrize(
    ("stage", "name", "edit", "named"),
    [
        # covariance x 0.01 (sigmas / 10): the interval would shrink tenfold.
        ("adjust", f"{POINTS3D_COVARIANCE_FACTOR.name}.parquet", _scale_covariance,
         "covariance does not match"),
        # every residual 0: a perfect fit.
        ("adjust", f"{RESIDUALS.name}.parquet",
         lambda t: t.assign(du_px=0.0, dv_px=0.0, residual_px=0.0), "do not reproduce"),
        # summary.json's u and interval halved.
        ("flatness", "summary.json", lambda s: json.dumps(
            {**json.loads(s), "flatness_u_mm": json.loads(s)["flatness_u_mm"] / 2,
             "flatness_ci95_mm": [v / 2 for v in json.loads(s)["flatness_ci95_mm"]]}),
         "flatness_u_mm stored"),
        # the report's verdict (FAIL) turned into PASS.
        ("report", "report.json", lambda s: json.dumps(
            {**json.loads(s), "verdict": {**json.loads(s)["verdict"], "verdict": "PASS",
                                          "status": "pass", "headline": "PASS"}}),
         "verdict verdict 'PASS' stored"),
    ],
)  # fmt: skip
def test_consistent_forgery_is_named(
    runs: tuple[Store, dict, dict],
    tmp_path: Path,
    stage: str,
    name: str,
    edit: Callable[[Any], Any],
    named: str,
) -> None:
    store, full = _copy_run(runs[0], runs[1], tmp_path)
    _forge(store, full, stage, name, edit)
    problems = recompute_problems(store, full)
    assert any(named in p and name in p for p in problems), problems


def test_no_covariance_is_a_labelled_run_without_uncertainty(
    runs: tuple[Store, dict, dict],
) -> None:
    store, _, bare = runs
    adjust_dir = Path(store.ref_from_run(bare, "adjust").dir)
    for schema in (POINTS3D_COVARIANCE, POINTS3D_COVARIANCE_FACTOR):
        assert not (adjust_dir / f"{schema.name}.parquet").exists()
    summary = json.loads((adjust_dir / "adjust_summary.json").read_text())
    assert summary["covariance"].startswith("not computed") and 0.5 < summary["sigma0"] < 2.0
    flat = json.loads((Path(store.ref_from_run(bare, "flatness").dir) / "summary.json").read_text())
    assert "flatness_u_mm" not in flat and flat["uncertainty"] == "none"
    assert "adjust.compute_covariance = false" in flat["flatness_no_uncertainty_reason"]
    rep_dir = Path(store.ref_from_run(bare, "report").dir)
    rep = json.loads((rep_dir / "report.json").read_text())
    assert rep["verdict"]["verdict"] == "NOT PROVEN"
    assert "adjust.compute_covariance = false" in rep["verdict"]["reason"]
    page = (rep_dir / "report.html").read_text()
    assert "NO UNCERTAINTY" in page and "adjust.compute_covariance = false" in page


def test_covariance_scaled_with_its_sigmas_is_caught_by_its_scale(
    runs: tuple[Store, dict, dict], tmp_path: Path
) -> None:
    # The forger scales the covariance by 0.01 and the points' sigmas by 0.1 together, so the
    # diagonal still matches; the covariance is then far below what the points' own rays imply.
    store, full = _copy_run(runs[0], runs[1], tmp_path)
    _forge(store, full, "adjust", f"{POINTS3D_COVARIANCE_FACTOR.name}.parquet",
           _scale_covariance)  # fmt: skip
    _forge(store, full, "adjust", "points3d.parquet",
           lambda t: t.assign(sx_mm=t.sx_mm * 0.1, sy_mm=t.sy_mm * 0.1, sz_mm=t.sz_mm * 0.1))  # fmt: skip
    problems = recompute_problems(store, full)
    assert any("what the points' own rays and sigma0 imply" in p for p in problems), problems
    assert not any("covariance does not match the points' sigmas" in p for p in problems)


def test_a_run_of_another_stage_version_is_said_not_blamed(
    runs: tuple[Store, dict, dict], monkeypatch: pytest.MonkeyPatch
) -> None:
    # A run made before a model change (flatness v5's noise-bias scale): its uncertainty follows
    # from that version's model, so this software says it cannot recompute it rather than list
    # every figure as altered.
    from dataclasses import replace

    store, full, _ = runs
    monkeypatch.setattr(flatness, "SPEC", replace(flatness.SPEC, version=flatness.SPEC.version + 1))
    problems = recompute_problems(store, full)
    assert len(problems) == 1, problems
    assert "made by flatness stage version" in problems[0]
    assert "flatness uncertainty is not recomputed" in problems[0]
