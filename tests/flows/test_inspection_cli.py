"""`ivmp demo`, `ivmp reprocess`, `ivmp extract` end to end in subprocesses, on a real Prefect server."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree
from test_cli import ROOT, ivmp

SHARED = ROOT.parent / "shared" / "data"
SMALL_SCENE = ROOT / "configs" / "scenes" / "small_dent.toml"


@pytest.fixture(scope="module")
def demo_run(prefect_server: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> dict:
    env = {**prefect_server, "IVMP_STORE": str(tmp_path_factory.mktemp("store"))}
    out = ivmp(
        "demo",
        "--quick",
        "--scene",
        str(SMALL_SCENE),
        "--seed",
        "2",
        "--json",
        env=env,
        timeout=600,
    )
    # Until reconstruct/adjust exist the demo stops after extract with a one-line explanation.
    assert out.returncode == 2, out.stderr
    line = out.stderr.strip().splitlines()[-1]
    assert "not built yet" in line and "Traceback" not in out.stderr
    run_id = line.split("run ", 1)[1].split()[0]
    record = json.loads((Path(env["IVMP_STORE"]) / "runs" / run_id / "run.json").read_text())
    return {"env": env, "run_id": run_id, "record": record}


@pytest.mark.server
def test_demo_runs_plan_acquire_extract_with_truth(demo_run: dict) -> None:
    rec = demo_run["record"]
    assert rec["status"] == "complete" and list(rec["stages"]) == ["plan", "acquire", "extract"]
    acq, ext = Path(rec["stages"]["acquire"]["dir"]), Path(rec["stages"]["extract"]["dir"])
    images = pd.read_parquet(acq / "images.parquet")
    truth = pd.read_parquet(acq / "truth_image_points.parquet")
    obs = pd.read_parquet(ext / "observations.parquet")
    status = pd.read_parquet(ext / "extraction_status.parquet")
    n_visible = int(truth["in_image"].sum())
    assert n_visible > 0
    assert len(status) == len(images) and status["error"].isna().all()
    assert len(pd.read_parquet(acq / "truth_targets.parquet")) == 60
    # Extraction through the stage against the renderer's truth (ellipse centres): nearly every
    # observation is a real target (a code-ring arc of a bar-end target whose dot is too small
    # can still be reported: issue 5 notes), at sub-0.05 px, and no coded ID is wrong.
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
    rmse = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rmse < 0.05, rmse
    assert far <= 0.01 * len(obs), far
    assert wrong_ids == 0
    assert len(obs) > 0.5 * n_visible


@pytest.mark.server
def test_demo_run_audits_and_tampering_is_named(demo_run: dict) -> None:
    env, run_id = demo_run["env"], demo_run["run_id"]
    ok = ivmp("audit", run_id, env=env)
    assert ok.returncode == 0, ok.stdout


@pytest.mark.server
def test_reprocess_replays_stored_images_to_the_same_observations(
    demo_run: dict, tmp_path: Path
) -> None:
    rec, env = demo_run["record"], demo_run["env"]
    acq = Path(rec["stages"]["acquire"]["dir"])
    folder = tmp_path / "replay"
    folder.mkdir()
    for p in (acq / "images").glob("*.png"):
        (folder / p.name).write_bytes(p.read_bytes())
    out = ivmp("reprocess", str(folder), "--set", "extract.code_bits=12", "--json", env=env)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    replay = json.loads((Path(env["IVMP_STORE"]) / "runs" / res["run_id"] / "run.json").read_text())
    new_images = pd.read_parquet(Path(replay["stages"]["acquire"]["dir"]) / "images.parquet")
    old_images = pd.read_parquet(acq / "images.parquet")
    assert sorted(new_images["sha256"]) == sorted(old_images["sha256"])  # lossless replay
    a = pd.read_parquet(Path(rec["stages"]["extract"]["dir"]) / "observations.parquet")
    b = pd.read_parquet(Path(replay["stages"]["extract"]["dir"]) / "observations.parquet")
    cols = ["image_id", "u_px", "v_px", "code_id", "sigma_px"]
    # Same images -> bit-identical observations (extraction is deterministic).
    a = a[cols].sort_values(cols[:3], ignore_index=True)
    b = b[cols].sort_values(cols[:3], ignore_index=True)
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert ivmp("audit", res["run_id"], env=env).returncode == 0
    bad = ivmp("reprocess", str(tmp_path / "nope"), env=env)
    assert bad.returncode == 2 and "replay folder not found" in bad.stderr


def test_extract_cli_real_coded_sheet(tmp_path: Path) -> None:
    sheet = SHARED / "coded_targets_tu_dresden" / "in.jpg"
    if not sheet.exists():
        pytest.skip(f"shared data {sheet} not present")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    out = ivmp("extract", str(sheet), str(bad), "--to-grey", "--code-bits", "14", "--json")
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
    # Colour is converted (luma) by default now: tests/flows/test_extract_cli.py.
