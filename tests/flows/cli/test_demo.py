"""`ivmp demo`, `rerun`, `reprocess`, `extract` end to end in subprocesses, on a real Prefect server.

One quick demo (4 x 4 binned cameras, the small dent scene) runs every stage; the other tests
rerun parts of it. Truth is read here only to check the results.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
from ivmp_core.geometry.camera_model import default_rig
from tests.flows.ivmp_process import ROOT, ivmp

SHARED = ROOT.parent / "shared" / "data"
SMALL_SCENE = ROOT / "configs" / "scenes" / "small_dent.toml"
STAGES = ["plan", "acquire", "calibrate", "extract", "reconstruct", "adjust", "flatness", "report"]


def _last_json(out: subprocess.CompletedProcess[str]) -> dict:
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _record(env: dict[str, str], run_id: str) -> dict:
    return json.loads((Path(env["IVMP_STORE"]) / "runs" / run_id / "run.json").read_text())


@pytest.fixture(scope="module")
def demo_run(prefect_server: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> dict:
    env = {**prefect_server, "IVMP_STORE": str(tmp_path_factory.mktemp("store"))}
    t0 = time.perf_counter()
    out = ivmp(
        "demo", "--quick", "--scene", str(SMALL_SCENE), "--seed", "2", "--json", env=env,
        timeout=900,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    res = _last_json(out)
    assert "Traceback" not in out.stderr
    return {"env": env, "res": res, "record": _record(env, res["run_id"]), "seconds": seconds}


def _stage_dir(record: dict, stage: str) -> Path:
    return Path(record["stages"][stage]["dir"])


def _true_ids(record: dict) -> dict[str, str]:
    """Label -> true target ID, through the tracks and the renderer's image truth."""
    rec, acq = _stage_dir(record, "reconstruct"), _stage_dir(record, "acquire")
    tracks = pd.read_parquet(rec / "tracks.parquet")
    obs = pd.read_parquet(_stage_dir(record, "extract") / "observations.parquet")
    truth = pd.read_parquet(acq / "truth_image_points.parquet")
    votes: dict[str, set[str]] = {}
    for image_id, g in tracks.groupby("image_id"):
        t = truth[truth["image_id"] == image_id]
        o = obs.iloc[g["obs_index"].to_numpy()]
        _, i = cKDTree(t[["ue_px", "ve_px"]].to_numpy()).query(o[["u_px", "v_px"]].to_numpy())
        for label, tid in zip(g["target_id"], t["target_id"].to_numpy()[i], strict=True):
            votes.setdefault(label, set()).add(str(tid))
    assert all(len(v) == 1 for v in votes.values()), "a label holds two physical targets"
    return {label: next(iter(v)) for label, v in votes.items()}


@pytest.mark.server
def test_demo_runs_every_stage_and_measures_the_panel(demo_run: dict) -> None:
    res, rec = demo_run["res"], demo_run["record"]
    assert {"run_id", "run_dir", "report", "flatness_mm"} <= set(res)
    assert rec["status"] == "complete" and list(rec["stages"]) == STAGES
    assert Path(res["report"]).is_file()
    acq, adj = _stage_dir(rec, "acquire"), _stage_dir(rec, "adjust")
    truth = pd.read_parquet(acq / "truth_targets.parquet").set_index("target_id")
    points = pd.read_parquet(adj / "points3d.parquet")
    ids = _true_ids(rec)
    # Every panel target, coded and uncoded, once; coded ones under their code.
    assert sorted(points["target_id"].map(ids)) == sorted(truth.index)
    coded = points[~points["target_id"].str.startswith("u")]
    assert (coded["target_id"] == coded["target_id"].map(ids)).all() and len(coded) == 12
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy()
    ref = truth.loc[points["target_id"].map(ids), ["x_mm", "y_mm", "z_mm"]].to_numpy()
    ca, cb = xyz.mean(0), ref.mean(0)
    u, _, vt = np.linalg.svd((xyz - ca).T @ (ref - cb))
    r = vt.T @ np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
    rmse = np.sqrt((((xyz - ca) @ r.T + cb - ref) ** 2).mean(0))
    # Quick mode: 4 x 4 binned pixels and 48 mm dots; the uncorrected ellipse eccentricity
    # (~0.05 px here) dominates, ~0.02-0.04 mm per axis (full resolution: bench/accuracy.py).
    assert rmse.max() < 0.07, rmse
    exact = evaluate_flatness(truth.to_numpy(), FlatnessParams(method="exact")).flatness_mm
    assert abs(res["flatness_mm"] - exact) < 0.06, (res["flatness_mm"], exact)
    bars = pd.read_parquet(adj / "scale_bars.parquet")
    assert sorted(bars["bar_id"]) == [1, 2]
    assert (bars["residual_mm"].abs() < 0.05).all()
    assert (bars["passed"] == (bars["residual_mm"].abs() <= bars["limit_mm"])).all()
    assert (adj / "points3d_covariance_factor.parquet").is_file()
    assert (adj / "points3d_covariance_blocks.parquet").is_file()
    assert (_stage_dir(rec, "reconstruct") / "colmap_text" / "points3D.txt").is_file()
    # The rig came from the plate campaign, not from the simulator's cameras.
    rig = json.loads((_stage_dir(rec, "calibrate") / "rig.json").read_text())
    assert rig["source"] == "simulated plate campaign"
    assert rig["main"]["fx"] != default_rig("quick").main.fx_px
    assert "truth" not in json.dumps(rec["config"]["reconstruct"]) + json.dumps(rig)


@pytest.mark.server
def test_demo_extraction_against_the_renderer_truth(demo_run: dict) -> None:
    rec = demo_run["record"]
    acq, ext = _stage_dir(rec, "acquire"), _stage_dir(rec, "extract")
    images = pd.read_parquet(acq / "images.parquet")
    truth = pd.read_parquet(acq / "truth_image_points.parquet")
    obs = pd.read_parquet(ext / "observations.parquet")
    status = pd.read_parquet(ext / "extraction_status.parquet")
    assert len(status) == len(images) and status["error"].isna().all()
    errs, wrong_ids, far = [], 0, 0
    for image_id, o in obs.groupby("image_id"):
        t = truth[truth["image_id"] == image_id]
        d, i = cKDTree(t[["ue_px", "ve_px"]].to_numpy()).query(o[["u_px", "v_px"]].to_numpy())
        far += int((d >= 0.5).sum())
        errs.append(d[d < 0.5])
        coded = o["code_id"].notna().to_numpy()
        wrong_ids += int(
            (o["code_id"].to_numpy()[coded] != t["code_id"].to_numpy()[i[coded]]).sum()
        )
    assert float(np.sqrt(np.mean(np.concatenate(errs) ** 2))) < 0.05
    assert far <= 0.01 * len(obs) and wrong_ids == 0
    assert len(obs) > 0.5 * int(truth["in_image"].sum())


@pytest.mark.server
def test_rerun_from_adjust_reuses_extract_and_reconstruct(demo_run: dict) -> None:
    env, parent = demo_run["env"], demo_run["record"]
    out = ivmp(
        "rerun", parent["run_id"], "--from", "adjust", "--set", "adjust.reject_k=6.0", "--json",
        env=env, timeout=600,
    )  # fmt: skip
    res = _last_json(out)
    rec = _record(env, res["run_id"])
    for stage in ("plan", "acquire", "calibrate", "extract", "reconstruct"):
        assert rec["stages"][stage]["cached"] is True
        assert rec["stages"][stage]["key"] == parent["stages"][stage]["key"]
    assert rec["stages"]["adjust"]["key"] != parent["stages"]["adjust"]["key"]
    assert rec["stages"]["adjust"]["cached"] is False
    assert abs(res["flatness_mm"] - demo_run["res"]["flatness_mm"]) < 0.01
    assert ivmp("audit", res["run_id"], env=env).returncode == 0


@pytest.mark.server
def test_bad_calibration_files_fail_one_line_and_keep_upstream(
    demo_run: dict, tmp_path: Path
) -> None:
    env, parent = demo_run["env"], demo_run["record"]
    not_cal = tmp_path / "points.json"
    not_cal.write_text('{"points": [[0, 0, 0]]}')
    out = ivmp(
        "rerun", parent["run_id"], "--from", "calibrate", "--set",
        f'calibrate.rig_file="{not_cal}"', env=env, timeout=600,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    line = out.stderr.strip().splitlines()[-1]
    assert "stage calibrate" in line and "not a rig calibration" in line
    assert "Traceback" not in out.stderr
    # A calibration of another camera (the full-resolution one): refused where it meets the images.
    other = json.loads((_stage_dir(parent, "calibrate") / "rig.json").read_text())
    full = default_rig("full")
    for cam in ("main", "assistant"):
        intr = full.intrinsics(cam)
        other[cam].update(
            fx=intr.fx_px, fy=intr.fy_px, cx=intr.cx_px, cy=intr.cy_px,
            width_px=intr.width_px, height_px=intr.height_px,
        )  # fmt: skip
    wrong = tmp_path / "other_camera.json"
    wrong.write_text(json.dumps(other))
    out = ivmp(
        "rerun", parent["run_id"], "--from", "calibrate", "--set",
        f'calibrate.rig_file="{wrong}"', env=env, timeout=600,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    line = out.stderr.strip().splitlines()[-1]
    assert "stage reconstruct" in line and "px" in line and "Traceback" not in out.stderr
    # Valid upstream stages (the parent's, and the new calibrate stage) stay stored and reusable.
    assert ivmp("audit", parent["run_id"], env=env).returncode == 0
    runs = sorted((Path(env["IVMP_STORE"]) / "runs").iterdir(), key=lambda p: p.stat().st_mtime)
    failed = json.loads((runs[-1] / "run.json").read_text())
    assert failed["status"] == "failed" and "reconstruct" not in failed["stages"]
    assert Path(failed["stages"]["calibrate"]["dir"], "manifest.json").is_file()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _recompute_extract(demo_run: dict, *runner: str) -> pd.DataFrame:
    """Move the parent's extract stage aside, rerun from extract on `runner`; new observations."""
    env, parent = demo_run["env"], demo_run["record"]
    stage = _stage_dir(parent, "extract")
    aside = stage.with_name(f".moved-{stage.name}-{time.time_ns()}")
    shutil.move(stage, aside)
    try:
        out = ivmp(
            "rerun", parent["run_id"], "--from", "extract", *runner, "--json", env=env,
            timeout=600,
        )  # fmt: skip
        rec = _record(env, _last_json(out)["run_id"])
        assert rec["stages"]["extract"]["cached"] is False
        assert rec["stages"]["extract"]["key"] == parent["stages"]["extract"]["key"]
        return pd.read_parquet(_stage_dir(rec, "extract") / "observations.parquet")
    finally:
        if not stage.exists():
            shutil.move(aside, stage)
        else:
            shutil.rmtree(aside)


@pytest.mark.slow  # re-extracts every image (and for reprocess, every stage)
@pytest.mark.server
def test_extraction_on_processes_is_bit_identical(demo_run: dict) -> None:
    before = pd.read_parquet(_stage_dir(demo_run["record"], "extract") / "observations.parquet")
    after = _recompute_extract(demo_run, "--runner", "processes")
    pd.testing.assert_frame_equal(before, after, check_exact=True)


@pytest.mark.slow  # re-extracts every image (and for reprocess, every stage)
@pytest.mark.server
def test_extraction_on_a_dask_cluster_is_bit_identical(demo_run: dict, tmp_path: Path) -> None:
    env = demo_run["env"]
    state = json.loads((Path(env["IVMP_HOME"]) / "prefect" / "server.json").read_text())
    dask = str(Path(sys.executable).parent / "dask")
    port = _free_port()
    worker_env = {**env, "PREFECT_API_URL": state["api_url"], "PYTHONPATH": str(ROOT)}
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            cwd=tmp_path,
            env=worker_env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
    ]
    address = f"tcp://127.0.0.1:{port}"
    try:
        for k in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        dask,
                        "worker",
                        address,
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                        "--host",
                        "127.0.0.1",
                        "--name",
                        f"w{k}",
                    ],
                    cwd=ROOT,
                    env=worker_env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )  # fmt: skip
            )
        import distributed

        with distributed.Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            before = pd.read_parquet(
                _stage_dir(demo_run["record"], "extract") / "observations.parquet"
            )
            after = _recompute_extract(demo_run, "--runner", "dask", "--address", address)
            prefixes = client.run_on_scheduler(
                lambda dask_scheduler: list(dask_scheduler.task_prefixes)
            )
        pd.testing.assert_frame_equal(before, after, check_exact=True)
        assert "extract_image_task" in prefixes, prefixes  # the images ran on the workers
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


@pytest.mark.slow  # re-extracts every image (and for reprocess, every stage)
@pytest.mark.server
def test_reprocess_replays_images_to_the_same_observations_and_points(
    demo_run: dict, tmp_path: Path
) -> None:
    rec, env = demo_run["record"], demo_run["env"]
    acq = _stage_dir(rec, "acquire")
    folder = tmp_path / "replay"
    folder.mkdir()
    for p in (acq / "images").glob("*.png"):
        (folder / p.name).write_bytes(p.read_bytes())
    missing = ivmp("reprocess", str(folder), env=env)
    assert missing.returncode == 2 and "calibrate.rig_file" in missing.stderr
    bars = pd.read_parquet(_stage_dir(rec, "adjust") / "scale_bars.parquet")
    spec = ", ".join(
        f'{{bar_id = {b.bar_id}, target_id_a = "{b.target_id_a}", target_id_b = '
        f'"{b.target_id_b}", certified_length_mm = {b.certified_length_mm}}}'
        for b in bars.itertuples()
    )
    out = ivmp(
        "reprocess", str(folder), "--set", "extract.code_bits=12",
        "--set", f'calibrate.rig_file="{_stage_dir(rec, "calibrate") / "rig.json"}"',
        "--set", f"adjust.scale_bars=[{spec}]", "--json", env=env, timeout=600,
    )  # fmt: skip
    res = _last_json(out)
    replay = _record(env, res["run_id"])
    new_images = pd.read_parquet(_stage_dir(replay, "acquire") / "images.parquet")
    old_images = pd.read_parquet(acq / "images.parquet")
    assert sorted(new_images["sha256"]) == sorted(old_images["sha256"])  # lossless replay
    cols = ["image_id", "u_px", "v_px", "code_id", "sigma_px"]
    a = pd.read_parquet(_stage_dir(rec, "extract") / "observations.parquet")[cols]
    b = pd.read_parquet(_stage_dir(replay, "extract") / "observations.parquet")[cols]
    pd.testing.assert_frame_equal(
        a.sort_values(cols[:3], ignore_index=True),
        b.sort_values(cols[:3], ignore_index=True),
        check_exact=True,
    )
    # Same images, same calibration, same certificates: the same points and flatness.
    pa = pd.read_parquet(_stage_dir(rec, "adjust") / "points3d.parquet")
    pb = pd.read_parquet(_stage_dir(replay, "adjust") / "points3d.parquet")
    np.testing.assert_allclose(
        pb[["x_mm", "y_mm", "z_mm"]].to_numpy(), pa[["x_mm", "y_mm", "z_mm"]].to_numpy(),
        atol=1e-6,
    )  # fmt: skip
    assert ivmp("audit", res["run_id"], env=env).returncode == 0
    bad = ivmp("reprocess", str(tmp_path / "nope"), env=env)
    assert bad.returncode == 2 and "replay folder not found" in bad.stderr


def test_extract_cli_real_coded_sheet(tmp_path: Path) -> None:
    sheet = SHARED / "coded_targets_tu_dresden" / "in.jpg"
    if not sheet.exists():
        pytest.skip(f"shared data {sheet} not present")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    out = ivmp("extract", str(sheet), str(bad), "--code-bits", "14", "--json")
    assert out.returncode == 2  # one image failed, the other was processed
    res = json.loads(out.stdout)
    ids = {t["code_id"] for t in res[0]["targets"] if t["code_id"] is not None}
    # The peer detector's IDs; 92 is decoded by us where the peer left the target undecoded.
    assert (
        {1, 3, 24, 43, 44, 49, 50, 70, 71, 91, 106, 107}
        <= ids
        <= {1, 3, 24, 43, 44, 49, 50, 70, 71, 91, 92, 106, 107}
    )
    assert all({"u_px", "v_px", "code_id", "sigma_px"} <= set(t) for t in res[0]["targets"])
    assert res[1]["error"] and res[1]["targets"] == [] and "not a readable image" in out.stderr
    colour = ivmp("extract", str(sheet), "--code-bits", "14", "--json")
    # Colour photos are converted by default (issue 8): the JSON names the conversion.
    assert colour.returncode == 0, colour.stderr
    assert json.loads(colour.stdout)[0]["grey_conversion"].startswith("luma BT.601")
    assert json.loads(colour.stdout)[0]["n_targets"] == res[0]["n_targets"]
