"""Acquisition stage: real drivers against pty simulators, rendered images, truth; kill -9 + resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[3]

# A small panel keeps the plan short (a few stations) so that two acquisitions fit in a test.
_ACQUIRE = textwrap.dedent("""
    import sys
    from ivmp_core.geometry.camera_model import default_rig
    from ivmp_core.planning.path_plan import PlanParams
    from ivmp_core.simulation.scene import SceneParams
    from tasks.stages import acquire, plan
    from tasks.stage import run_stage
    from tasks.stages.acquire import AcquireParams
    from tasks.storage.store import Store

    store = Store(sys.argv[1])
    scene = SceneParams.model_validate({"antenna": {"length_mm": 3000, "width_mm": 1200},
                                        "targets": {"count": 40, "coded_count": 8, "diameter_mm": 48},
                                        "scale_bars": {"length_mm": 600}})
    p = plan.PlanStageParams(scene=scene, rig=default_rig("quick"), plan=PlanParams())
    planned = run_stage(store, plan.SPEC, p, {}, plan._compute)
    params = AcquireParams(seed=3).fast_simulation()
    res = run_stage(store, acquire.SPEC, params, {"plan": planned.ref}, acquire._compute,
                    resumable=True, quiet=True)
    print(res.ref.dir)
""")

VOLATILE = (
    "frame_t_ns",
    "trigger_counter",
    "trigger_device_time_us",
    "trigger_t_ns",
    "readback_t_ns",
)


def _acquire(store: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", _ACQUIRE, str(store)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(proc: subprocess.Popen[str]) -> Path:
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return Path(out.strip().splitlines()[-1])


def test_kill_inside_a_station_keeps_completed_stations_and_reacquires_the_cut_one(
    tmp_path: Path,
) -> None:
    """The stated resume guarantee (tasks/stages/acquire.py): stations completed before a `kill -9`
    are kept bit for bit; the station being acquired is acquired again and says so."""
    reference = _finish(_acquire(tmp_path / "a"))
    images_ref = pd.read_parquet(reference / "images.parquet")
    n_stations = images_ref["station_id"].nunique()
    assert n_stations >= 4 and len(images_ref) == 2 * n_stations
    assert (images_ref["interrupted_attempts"] == 0).all()

    proc = _acquire(tmp_path / "b")
    stages = tmp_path / "b" / "stages" / "acquire"
    partial: Path | None = None
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and partial is None:
        # Kill once two stations are complete: the next one is then under way (its marker is
        # written before the platform moves, its record after its images).
        for stations in stages.glob(".partial-*/stations"):
            if len(list(stations.glob("*.json"))) >= 2:
                partial = stations.parent
        time.sleep(0.01)
    assert partial is not None, "acquisition made no progress"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # What the kill left is read after it: the station(s) cut are those with a marker and no
    # record (the next one is started while the current one is read, so there can be two; a
    # station whose record was written just before the kill is complete, marker or not).
    done_before = {p.stem for p in (partial / "stations").glob("*.json")}
    cut_stations = {
        int(p.stem) for p in (partial / "stations").glob("*.started") if p.stem not in done_before
    }
    assert 2 <= len(done_before) < n_stations and cut_stations, (done_before, cut_stations)
    kept = {p.name: p.read_bytes() for p in (partial / "images").glob("s*.png")}
    assert not list(stages.glob("[!.]*")), "looks complete after kill"

    resumed = _finish(_acquire(tmp_path / "b"))
    images = pd.read_parquet(resumed / "images.parquet")
    assert images["image_id"].is_unique and len(images) == len(images_ref)
    by_id = images.set_index("image_id")
    ref_by_id = images_ref.set_index("image_id")
    for sid in sorted(int(s) for s in done_before):
        for cam in ("main", "assistant"):
            image_id = f"s{sid:03d}_{cam}"
            # Bit for bit: the very file kept from before the kill, equal to the reference.
            data = (resumed / "images" / f"{image_id}.png").read_bytes()
            assert data == kept[f"{image_id}.png"]
            assert by_id.loc[image_id, "sha256"] == ref_by_id.loc[image_id, "sha256"]
            assert by_id.loc[image_id, "interrupted_attempts"] == 0
    again = images[images["station_id"].isin(cut_stations)]
    assert len(again) == 2 * len(cut_stations) and (again["interrupted_attempts"] == 1).all()
    others = images[~images["station_id"].isin(cut_stations)]
    assert (others["interrupted_attempts"] == 0).all()
    # The re-acquired station's images and truth agree: its truth poses are its own.
    poses = pd.read_parquet(resumed / "truth_poses.parquet")
    assert set(poses.loc[poses["station_id"].isin(cut_stations), "image_id"]) == set(
        again["image_id"]
    )
    log = pd.read_parquet(resumed / "device_log.parquet")
    assert (log["outcome"] == "ok").mean() > 0.9 and log["device"].nunique() >= 6
    assert not (resumed / "stations").exists()


def test_acquired_stage_contents_and_positioning_truth(tmp_path: Path) -> None:
    ref = _finish(_acquire(tmp_path / "s"))
    images = pd.read_parquet(ref / "images.parquet")
    for rel in images["path"]:
        assert (ref / rel).is_file()
    assert set(images["camera"]) == {"main", "assistant"}
    truth = pd.read_parquet(ref / "truth_targets.parquet")
    assert len(truth) == 40 and truth["target_id"].is_unique
    poses = pd.read_parquet(ref / "truth_poses.parquet").merge(
        images, on=["image_id", "station_id", "camera"]
    )
    # The achieved pose differs from the commanded one by the devices' positioning error,
    # within the simulated spec (AGV 10 mm, axes 0.5 deg), and it is what the images show.
    assert (poses["true_agv_x_mm"] - poses["commanded_agv_x_mm"]).abs().max() <= 10.0
    errors = {
        axis: (poses[f"true_{axis}_deg"] - poses[f"commanded_{axis}_deg"]).abs().max()
        for axis in ("pan", "tilt", "roll")
    }
    assert max(errors.values()) <= 0.5 and max(errors.values()) > 0.0, errors  # an axis that never
    # moves stays exactly at home, so only some axes carry an error
    points = pd.read_parquet(ref / "truth_image_points.parquet")
    assert set(points["image_id"]) <= set(images["image_id"])


def test_acquisition_on_ports_from_config(tmp_path: Path) -> None:
    """simulate=False: the drivers open the ports named in the device config (here: simulators
    started apart, as real devices would be) and the configured camera backend captures."""
    from devices.sim.simulator_set import run_simulators
    from ivmp_core.geometry.camera_model import default_rig
    from ivmp_core.planning.path_plan import PlanParams
    from ivmp_core.simulation.scene import SceneParams
    from tasks.stage import run_stage
    from tasks.stages import acquire, plan
    from tasks.stages.acquire import AcquireParams
    from tasks.storage.store import Store

    store = Store(tmp_path)
    scene = SceneParams.model_validate(
        {
            "antenna": {"length_mm": 3000, "width_mm": 1200},
            "targets": {"count": 40, "coded_count": 8, "diameter_mm": 48},
            "scale_bars": {"length_mm": 600},
        }
    )
    planned = run_stage(
        store,
        plan.SPEC,
        plan.PlanStageParams(scene=scene, rig=default_rig("quick"), plan=PlanParams()),
        {},
        plan._compute,
    )
    fast = AcquireParams().fast_simulation()
    with run_simulators(fast.devices, seed=5) as sims:
        devices = fast.devices.model_copy(
            update={"platform": fast.devices.platform.with_ports(dict(sims))}
        )
        params = fast.model_copy(update={"simulate": False, "devices": devices})
        res = run_stage(
            store,
            acquire.SPEC,
            params,
            {"plan": planned.ref},
            acquire._compute,
            resumable=True,
            quiet=True,
        )
    ref = Path(res.ref.dir)
    images = pd.read_parquet(ref / "images.parquet")
    assert (
        len(images) == 2 * images["station_id"].nunique()
        and (ref / images["path"].iloc[0]).is_file()
    )
    # Nothing is known to be true on real devices: no truth tables, only what the devices said.
    assert not list(ref.glob("truth_*.parquet"))
    assert (images["readback_agv_x_mm"] - images["commanded_agv_x_mm"]).abs().max() <= 10.0
    assert len(pd.read_parquet(ref / "device_log.parquet")) > 0
