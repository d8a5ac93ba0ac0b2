"""`ivmp compare` (contract 11) and `ivmp audit --recompute` (contract 12) on stored point runs."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from flows.audit_recompute import recompute_problems
from flows.compare import (
    RunPoints,
    _check_same_panel,
    changes_from_parent,
    compare_reference,
    compare_runs,
)
from flows.nightly_config import NightlyConfig, NightlyTolerances
from ivmp_core.errors import InputError
from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
from ivmp_core.flatness.uncertainty import UncertaintyParams
from tasks.sources.point_files import source_params
from tasks.stage import run_stage
from tasks.stages import flatness as flatness_stage
from tasks.stages import points as points_stage
from tasks.storage.schemas import POINTS3D
from tasks.storage.store import Store, sha256_file
from tests.flows.ivmp_process import ivmp
from tests.ivmp_core.flatness.flatness_cases import deformed_panel

N, N_CODED, SIGMA = 80, 20, 0.01


@pytest.fixture
def store_env(prefect_server: dict[str, str], tmp_path: Path) -> dict[str, str]:
    return {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}


def _ids() -> list[str]:
    return [str(i + 1) for i in range(N_CODED)] + [f"u{i:04d}" for i in range(N - N_CODED)]


def _inspection(truth: np.ndarray, seed: int, path: Path) -> Path:
    """One 'inspection': truth + noise, in its own datum, uncoded labels in its own order."""
    rng = np.random.default_rng(seed)
    rot = Rotation.from_euler("xyz", rng.normal(0, 0.01, 3), degrees=True).as_matrix()
    pts = (truth + rng.normal(0, SIGMA, truth.shape)) @ rot.T + rng.normal(0, 1, 3)
    perm = np.concatenate([np.arange(N_CODED), N_CODED + rng.permutation(N - N_CODED)])
    df = pd.DataFrame(pts[perm], columns=["x", "y", "z"]).assign(
        target_id=_ids(), sx_mm=SIGMA, sy_mm=SIGMA, sz_mm=SIGMA
    )
    df.to_csv(path, index=False)
    return path


def _json(env: dict[str, str], *args: str) -> dict:
    out = ivmp(*args, "--json", env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _stored_points_run(store: Store, csv: Path) -> str:
    """What `ivmp flatness CSV --store` stores (points + flatness stages), without Prefect."""
    params = FlatnessParams(method="lsq", uncertainty={"draws": 50, "adaptive": False})
    pts = run_stage(
        store, points_stage.SPEC, source_params(csv), {}, points_stage._compute, path=str(csv)
    )
    flat = run_stage(
        store, flatness_stage.SPEC, params, {"points": pts.ref}, flatness_stage._compute
    )
    run_id = store.new_run_id()
    stages = {
        r.ref.stage: {"key": r.ref.key, "dir": r.ref.dir, "cached": r.cached, "seconds": r.seconds}
        for r in (pts, flat)
    }
    record = {"run_id": run_id, "pipeline": "points", "status": "complete", "stages": stages}
    store.write_run(run_id, {**record, "config": {"flatness": params.model_dump(mode="json")}})
    return run_id


def test_compare_repeatability_reference_nightly_and_recompute(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    env = {**os.environ, "IVMP_STORE": str(store.root)}
    truth = deformed_panel("waves", n=N, amplitude_mm=0.3, seed=7, noise_mm=0.02)
    ids = [
        _stored_points_run(store, _inspection(truth, k, tmp_path / f"r{k}.csv")) for k in range(3)
    ]
    rep = _json(env, "compare", *ids)  # the CLI reads the store only: no server needed
    flat = np.array([r["flatness_mm"] for r in rep["runs"]])
    assert [r["run_id"] for r in rep["runs"]] == ids
    assert rep["flatness_std_mm"] == pytest.approx(flat.std(ddof=1), abs=1e-12)
    assert rep["flatness_range_mm"] == pytest.approx(np.ptp(flat), abs=1e-12)
    assert rep["n_common_targets"] == N  # uncoded ones matched by position despite new labels
    # 3 runs: the per-target std has 2 degrees of freedom; RMS over 80 targets within 20 %.
    assert np.allclose(rep["coord_std_mm"], SIGMA, rtol=0.2), rep["coord_std_mm"]

    # Reference instrument: the truth in another frame, with 5 um noise, by ID (coded) and
    # tracker labels for the uncoded ones.
    rng = np.random.default_rng(11)
    rot = Rotation.from_euler("xyz", [2, -1, 40], degrees=True).as_matrix()
    ref_pts = truth @ rot.T + [1000, 2000, 300] + rng.normal(0, 0.005, truth.shape)
    ref_ids = [str(i + 1) for i in range(N_CODED)] + [f"u-T{i}" for i in range(N - N_CODED)]
    ref_path = tmp_path / "tracker.csv"
    pd.DataFrame(ref_pts, columns=["x_mm", "y_mm", "z_mm"]).assign(
        target_id=ref_ids, sx_mm=0.005, sy_mm=0.005, sz_mm=0.005
    ).to_csv(ref_path, index=False)
    out = _json(env, "compare", ids[0], "--reference", str(ref_path), "--draws", "60")
    assert out["n_common"] == N
    assert np.allclose(out["rmse_mm"], np.hypot(SIGMA, 0.005), rtol=0.3), out["rmse_mm"]
    assert out["reference_flatness_mm"] == pytest.approx(
        evaluate_flatness(ref_pts).flatness_mm, abs=1e-12
    )
    assert out["difference_mm"] == pytest.approx(
        out["flatness_mm"] - out["reference_flatness_mm"], abs=1e-15
    )
    assert out["difference_u_mm"] == pytest.approx(
        np.hypot(out["flatness_u_mm"], out["reference_flatness_u_mm"])
    )

    params = UncertaintyParams(draws=50, adaptive=False)
    bad = pd.read_csv(ref_path, dtype={"target_id": str})
    cases = {
        "duplicate target ID(s) 3": bad.assign(target_id=bad.target_id.replace("2", "3")),
        "unknown to run": bad.assign(target_id=bad.target_id.replace("5", "99")),
        "3 targets in common": bad.iloc[[0, 1, 2, *range(N_CODED, N)]],
    }
    for words, frame in cases.items():
        frame.to_csv(tmp_path / "bad.csv", index=False)
        with pytest.raises(InputError, match=re.escape(words)):
            compare_reference(store, ids[0], tmp_path / "bad.csv", params)
    with pytest.raises(InputError, match="given twice"):
        compare_runs(store, [ids[0], ids[0]])
    one_line = ivmp("compare", ids[0], "--reference", str(tmp_path / "bad.csv"), env=env)
    assert one_line.returncode == 2 and len(one_line.stderr.strip().splitlines()) == 1

    # Nightly: a rerun compared with its parent; two inspections differ by ~SIGMA everywhere.
    tol = NightlyTolerances(flatness_mm=1e-4, coordinate_mm=1e-3)
    assert changes_from_parent(store, ids[0], ids[0], tol) == []
    flags = changes_from_parent(store, ids[0], ids[1], tol)
    assert any(f.startswith("flatness_mm ") for f in flags), flags
    assert any(f.startswith("z of target ") for f in flags), flags
    loose = NightlyTolerances(flatness_mm=1.0, coordinate_mm=100.0)
    assert changes_from_parent(store, ids[0], ids[1], loose) == []

    # Contract 12: intact -> nothing; points3d altered (with its manifest) -> the figure named.
    record = store.read_run(ids[0])
    assert recompute_problems(store, record) == []
    _alter_points(store, record)
    problems = recompute_problems(store, record)
    assert problems and all("points3d.parquet" in p for p in problems), problems
    assert any("exact flatness of scope 'all' flatness_mm stored" in p for p in problems)


def _alter_points(store: Store, record: dict) -> None:
    """Move one target 50 um and write the new sha256 into the manifest, as a forger would."""
    ref = store.ref_from_run(record, "points")
    table = store.read_table(ref, POINTS3D)
    k = int(np.argmax(table["z_mm"].to_numpy()))
    table.loc[k, "z_mm"] += 0.05
    stage_dir = Path(ref.dir)
    points_file = stage_dir / "points3d.parquet"
    points_file.chmod(0o644)
    POINTS3D_writer(table, points_file)
    manifest_path = stage_dir / "manifest.json"
    manifest_path.chmod(0o644)
    manifest = json.loads(manifest_path.read_text())
    manifest["files"]["points3d.parquet"] = {
        "sha256": sha256_file(points_file),
        "bytes": points_file.stat().st_size,
    }
    manifest_path.write_text(json.dumps(manifest))


@pytest.mark.server
def test_audit_recompute_cli_on_a_stored_run(store_env: dict[str, str], tmp_path: Path) -> None:
    truth = deformed_panel("bow", n=N, amplitude_mm=0.3, seed=8, noise_mm=0.02)
    csv = _inspection(truth, 0, tmp_path / "p.csv")
    run = _json(
        store_env,
        "flatness",
        str(csv),
        "--store",
        "--set",
        "flatness.uncertainty.draws=50",
        "--set",
        "flatness.uncertainty.adaptive=false",
    )
    assert ivmp("audit", run["run_id"], "--recompute", env=store_env).returncode == 0
    store = Store(store_env["IVMP_STORE"])
    _alter_points(store, store.read_run(run["run_id"]))
    assert ivmp("audit", run["run_id"], env=store_env).returncode == 0  # hashes cannot see it
    audit = ivmp("audit", run["run_id"], "--recompute", env=store_env)
    assert audit.returncode != 0
    assert "points3d.parquet" in audit.stdout and "flatness_mm" in audit.stdout, audit.stdout


def POINTS3D_writer(table: pd.DataFrame, path: Path) -> None:  # noqa: N802
    import pyarrow.parquet as pq

    pq.write_table(POINTS3D.to_arrow(table), path)


def test_runs_are_judged_one_panel_by_what_they_measured_not_by_their_scene() -> None:
    truth = deformed_panel("waves", n=N, amplitude_mm=0.3, seed=7, noise_mm=0.02)
    rng = np.random.default_rng(2)

    def run(run_id: str, xyz: np.ndarray, scene: dict | None) -> RunPoints:
        rot = Rotation.from_euler("xyz", rng.normal(0, 5, 3), degrees=True).as_matrix()
        pts = (xyz + rng.normal(0, SIGMA, xyz.shape)) @ rot.T + rng.normal(0, 100, 3)
        frame = pd.DataFrame(pts, columns=["x_mm", "y_mm", "z_mm"]).assign(target_id=_ids())
        return RunPoints(run_id, None, frame, 1, scene, {})  # type: ignore[arg-type]

    # A replay of a demo's images records no scene (or another one): still the same panel.
    _check_same_panel([run("demo", truth, {"seed": 0}), run("replay", truth, None)])
    _check_same_panel([run("demo", truth, {"seed": 0}), run("replay", truth, {"seed": 1})])
    # Two real panels whose coded targets carry the same IDs (no scene recorded): refused.
    other = deformed_panel("waves", n=N, amplitude_mm=0.3, seed=8, noise_mm=0.02)
    with pytest.raises(
        InputError, match="run a and run b are of different panels: their 20 common"
    ):
        _check_same_panel([run("a", truth, None), run("b", other, None)])
    # A 0.5 % scale error is a measurement error that must show, not another panel.
    _check_same_panel([run("a", truth, None), run("b", truth * 1.005, None)])


def test_a_reference_in_metres_or_with_a_negative_sigma_is_one_line(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    truth = deformed_panel("waves", n=N, amplitude_mm=0.3, seed=7, noise_mm=0.02)
    run_id = _stored_points_run(store, _inspection(truth, 0, tmp_path / "r0.csv"))
    ref = pd.DataFrame(truth / 1000.0, columns=["x_mm", "y_mm", "z_mm"]).assign(
        target_id=_ids(), sx_mm=0.005, sy_mm=0.005, sz_mm=0.005
    )
    ref.to_csv(tmp_path / "metres.csv", index=False)
    params = UncertaintyParams(draws=50)
    with pytest.raises(InputError, match=r"0\.001 x those of run .*it looks like metres") as e:
        compare_reference(store, run_id, tmp_path / "metres.csv", params)
    assert "metres.csv" in str(e.value)
    ref = ref.assign(x_mm=truth[:, 0], y_mm=truth[:, 1], z_mm=truth[:, 2])
    ref.loc[6, "sy_mm"] = -0.005
    ref.to_csv(tmp_path / "neg.csv", index=False)
    with pytest.raises(InputError) as e:
        compare_reference(store, run_id, tmp_path / "neg.csv", params)
    assert str(e.value) == (
        f"{tmp_path / 'neg.csv'}: column sy_mm row 7 is negative (-0.005); a sigma is >= 0"
    )


def test_nightly_artifact_names_what_changed() -> None:
    from flows.nightly_flow import _markdown

    rows = [
        {"parent_run": "p1", "run_id": "r1", "status": "complete", "flatness_mm": 0.5},
        {
            "parent_run": "p2",
            "run_id": "r2",
            "status": "changed",
            "flatness_mm": 0.25,
            "changes": ["flatness_mm 0.250000 -> 0.251000 mm", "QA gate sigma0: passed -> FAILED"],
        },
    ]
    md = _markdown(NightlyConfig(), rows)
    assert "| p1 | r1 | complete | 0.500000 | nothing |" in md
    assert "| p2 | r2 | changed | 0.250000 | flatness_mm 0.250000 -> 0.251000 mm<br>QA gate" in md
    assert "Tolerances: flatness 0.0005 mm" in md


def test_scale_free_runs_are_aligned_by_a_similarity_and_say_so() -> None:
    """Issue 18: two self-calibrated runs without a bar differ by their nominal baselines'
    scale; a rigid fit would show that as an error (and miss the uncoded targets)."""
    from flows.compare import compare_loaded

    truth = deformed_panel("waves", n=N, amplitude_mm=0.3, seed=7, noise_mm=0.02)
    rng = np.random.default_rng(5)

    def run(run_id: str, scale: float, label: str | None) -> RunPoints:
        rot = Rotation.from_euler("xyz", rng.normal(0, 5, 3), degrees=True).as_matrix()
        pts = scale * (truth + rng.normal(0, SIGMA, truth.shape)) @ rot.T + rng.normal(0, 100, 3)
        perm = np.concatenate([np.arange(N_CODED), N_CODED + rng.permutation(N - N_CODED)])
        frame = pd.DataFrame(pts[perm], columns=["x_mm", "y_mm", "z_mm"]).assign(target_id=_ids())
        flat = {"flatness_mm": 0.6 * scale, "scale": label}
        return RunPoints(run_id, None, frame, 1, None, flat)  # type: ignore[arg-type]

    out = compare_loaded([run("a", 1.0, "unknown"), run("b", 1.013, "unknown")])
    assert out["alignment"] == "similarity" and "scale-free" in out["units"]
    assert out["scales"][1] == pytest.approx(1 / 1.013, abs=2e-5)
    assert out["n_common_targets"] == N  # uncoded ones matched by position despite 1.3 %
    assert np.allclose(out["coord_std_mm"], SIGMA, rtol=0.25), out["coord_std_mm"]
    # Two runs: their difference has sqrt(2) sigma per axis.
    assert np.allclose(out["rms_to_first_mm"][0], np.sqrt(2) * SIGMA, rtol=0.25)
    # Flatness in the first run's units: the nominal scale difference is gone.
    assert out["flatness_range_mm"] == pytest.approx(0.0, abs=1e-4)
    assert out["runs"][1]["flatness_in_first_run_units"] == pytest.approx(0.6, abs=1e-4)
    # One metric run and one scale-free: still a similarity. Two metric runs: rigid, and a
    # scale error shows (here 0.2 %: ~10 mm over the 10 m panel, many times the noise).
    assert compare_loaded([run("m", 1.0, "bars"), run("f", 1.01, "unknown")])["alignment"] == (
        "similarity"
    )
    rigid = compare_loaded([run("m", 1.0, "bars"), run("n", 1.0002, "bars")])
    assert rigid["alignment"] == "rigid" and rigid["units"] == "mm"
    assert rigid["scales"] == [1.0, 1.0] and max(rigid["coord_std_mm"]) > 5 * SIGMA


def test_a_scale_free_run_meets_a_reference_by_a_similarity(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 18: a self-calibrated run without a bar is in nominal units (here 0.8 x mm); the
    reference comparison fits a similarity and brings lengths, flatness and u to mm."""
    import dataclasses

    import flows.compare as compare

    store = Store(tmp_path / "store")
    truth = deformed_panel("waves", n=N, amplitude_mm=0.3, seed=7, noise_mm=0.02)
    nominal = tmp_path / "nominal.csv"
    _inspection(truth, 0, nominal)
    df = pd.read_csv(nominal, dtype={"target_id": str})
    df[["x", "y", "z", "sx_mm", "sy_mm", "sz_mm"]] *= 0.8
    df.to_csv(nominal, index=False)
    run_id = _stored_points_run(store, nominal)
    rng = np.random.default_rng(11)
    ref_path = tmp_path / "tracker.csv"
    pd.DataFrame(truth + rng.normal(0, 0.005, truth.shape), columns=_XYZ_COLS).assign(
        target_id=_ids(), sx_mm=0.005, sy_mm=0.005, sz_mm=0.005
    ).to_csv(ref_path, index=False)
    params = UncertaintyParams(draws=60, adaptive=False)
    rigid = compare_reference(store, run_id, ref_path, params)
    assert rigid["alignment"] == "rigid" and max(rigid["rmse_mm"]) > 100 * SIGMA

    real_load = compare.load_run

    def scale_free(store: Store, rid: str) -> RunPoints:
        r = real_load(store, rid)
        return dataclasses.replace(r, flatness={**r.flatness, "scale": "unknown"})

    monkeypatch.setattr(compare, "load_run", scale_free)
    out = compare_reference(store, run_id, ref_path, params)
    assert out["alignment"] == "similarity"
    assert out["scale"] == pytest.approx(1.25, rel=1e-3)
    assert np.allclose(out["rmse_mm"], np.hypot(SIGMA, 0.005), rtol=0.3), out["rmse_mm"]
    # The run's flatness and u in mm: the same as the reference's within the noise.
    assert abs(out["difference_mm"]) < 3 * out["difference_u_mm"]
    # Every uncoded target matched by position after the similarity; not after a rigid fit.
    assert out["n_common"] == N and rigid["n_common"] < N


_XYZ_COLS = ["x_mm", "y_mm", "z_mm"]
