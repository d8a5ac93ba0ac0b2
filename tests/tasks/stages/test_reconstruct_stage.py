"""Reconstruct stage on observation-level simulations (no rendering): tables, COLMAP files, errors.

The upstream stages (acquire's image index, extract's observations, calibrate's rig.json) are
written straight into a store from `simulate_observations`; the truth is used only to check.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig, default_rig
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
from ivmp_core.simulation.observations import ObservationNoise, simulate_observations
from ivmp_core.simulation.scene import Scene, SceneParams, build_scene
from tasks.stage import run_stage
from tasks.stages import reconstruct
from tasks.storage.schemas import IMAGES, MATCH_LOG, OBSERVATIONS, RECON_POINTS, RECON_POSES, TRACKS
from tasks.storage.store import StageRef, Store

SMALL = SceneParams.model_validate(
    {
        "antenna": {"length_mm": 3000, "width_mm": 1200},
        "targets": {"count": 60, "coded_count": 12},
        "deformation": {"kind": "dent", "amplitude_mm": 0.5},
        "scale_bars": {"length_mm": 600},
    }
)


@dataclass(frozen=True)
class Upstream:
    store: Store
    refs: dict[str, StageRef]
    scene: Scene
    truth: pd.DataFrame  # image_id, target_id (true), u_px, v_px per observation row


def write_stage(store: Store, name: str, key: str, tables: dict, files: dict) -> StageRef:
    """A stand-in upstream stage with the given tables and text files."""
    with (
        store.lock(name, key),
        store.write_stage(name, key, version=1, params={}, inputs={}) as writer,
    ):
        for schema, df in tables.items():
            writer.write_table(schema, df)
        for rel, text in files.items():
            writer.file(rel).write_text(text)
    ref = store.lookup(name, key)
    assert ref is not None
    return ref


def rig_json(rig: Rig) -> str:
    """A calibrate stage's rig.json for `rig` (the `ivmp calibrate --json` form)."""
    cams = {
        c: {
            "fx": i.fx_px,
            "fy": i.fy_px,
            "cx": i.cx_px,
            "cy": i.cy_px,
            "dist": list(i.dist),
            "width_px": i.width_px,
            "height_px": i.height_px,
        }
        for c, i in (("main", rig.main), ("assistant", rig.assistant))
    }
    return json.dumps(
        {"rms_px": 0.02, **cams, "assistant_from_main": {"R": rig.R, "t_mm": rig.t_mm}}
    )


def simulated_upstream(
    root: Path,
    rig: Rig | None = None,
    calibration: Rig | None = None,
    seed: int = 0,
    scene_params: SceneParams = SMALL,
) -> Upstream:
    rig = rig or default_rig("full")
    scene = build_scene(scene_params)
    stations = plan_stations(scene, rig, PlanParams()).stations
    poses = {int(r["station_id"]): planned_pose(r) for _, r in stations.iterrows()}
    sim = simulate_observations(scene, rig, poses, ObservationNoise(seed=seed))
    store = Store(root)
    images = sim.images.assign(path="", sha256="", bit_depth=8)
    refs = {
        "acquire": write_stage(store, "acquire", f"a{seed:019d}", {IMAGES: images}, {}),
        "extract": write_stage(
            store, "extract", f"e{seed:019d}", {OBSERVATIONS: sim.observations}, {}
        ),
        "calibrate": write_stage(
            store, "calibrate", f"c{seed:019d}", {}, {"rig.json": rig_json(calibration or rig)}
        ),
    }
    return Upstream(store, refs, scene, sim.truth)


@pytest.fixture(scope="module")
def upstream(tmp_path_factory: pytest.TempPathFactory) -> Upstream:
    return simulated_upstream(tmp_path_factory.mktemp("store"))


def run_reconstruct(up: Upstream, params: ReconstructParams | None = None) -> StageRef:
    res = run_stage(
        up.store, reconstruct.SPEC, params or ReconstructParams(), up.refs, reconstruct._compute
    )
    return res.ref


def test_reconstruct_stage_tables_and_colmap_model(upstream: Upstream) -> None:
    ref = run_reconstruct(upstream)
    store = upstream.store
    poses = store.read_table(ref, RECON_POSES)
    tracks = store.read_table(ref, TRACKS)
    points = store.read_table(ref, RECON_POINTS)
    store.read_table(ref, MATCH_LOG)
    assert poses["registered"].all()
    # Every target seen in two images or more is reconstructed, with the right correspondences.
    true_ids = upstream.truth["target_id"].astype(str).to_numpy()
    coded = tracks[~tracks["target_id"].str.startswith("u")]
    assert (coded["target_id"].to_numpy() == true_ids[coded["obs_index"]]).all()
    uncoded = tracks[tracks["target_id"].str.startswith("u")]
    label_truth = pd.Series(true_ids[uncoded["obs_index"]]).groupby(uncoded["target_id"].to_numpy())
    assert (label_truth.nunique() == 1).all()  # one label = one physical target
    seen = upstream.truth.groupby("target_id")["image_id"].nunique()
    assert len(points) == int((seen >= 2).sum())
    assert len(tracks) > 0.98 * len(upstream.truth)
    summary = json.loads((Path(ref.dir) / "reconstruct_summary.json").read_text())
    assert summary["n_registered"] == len(poses)
    for folder in ("colmap", "colmap_text"):
        model = pycolmap.Reconstruction(str(Path(ref.dir) / folder))
        assert model.num_points3D() == len(points)
        assert model.num_reg_images() == 2 * len(poses)
    assert (Path(ref.dir) / "colmap_text" / "points3D.txt").is_file()
    assert (Path(ref.dir) / "colmap" / "points3D.bin").is_file()
    again = run_stage(
        store, reconstruct.SPEC, ReconstructParams(), upstream.refs, reconstruct._compute
    )
    assert again.cached and again.ref == ref


def test_a_calibration_of_another_camera_is_refused(tmp_path: Path) -> None:
    up = simulated_upstream(tmp_path, calibration=default_rig("quick"))
    with pytest.raises(InputError) as err:
        run_reconstruct(up)
    assert "\n" not in str(err.value) and "px" in str(err.value)
    assert not list((tmp_path / "stages" / "reconstruct").glob("[0-9a-f]*"))


def test_too_few_observations_is_one_line(tmp_path: Path) -> None:
    up = simulated_upstream(tmp_path)
    obs = up.store.read_table(up.refs["extract"], OBSERVATIONS)
    few = obs.groupby("image_id").head(2).reset_index(drop=True)
    up.refs["extract"] = write_stage(up.store, "extract", "f" * 20, {OBSERVATIONS: few}, {})
    with pytest.raises(InputError) as err:
        run_reconstruct(up)
    assert "\n" not in str(err.value)
    # The upstream stages are still stored and reusable.
    assert all(up.store.lookup(r.stage, r.key) is not None for r in up.refs.values())
    assert np.isfinite(len(few))
