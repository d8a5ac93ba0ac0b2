"""Stage `acquire`: drive, settle, trigger and capture at every planned station; resumable.

Reads: the `plan` stage (stations in route order; its manifest holds the scene and rig).
Writes: `images/<image_id>.png` (lossless), `images.parquet` (index: sha256, station, camera,
device readbacks, trigger record), `device_log.parquet` (every Modbus exchange, timed) and, for
simulated runs, the truth: `truth_targets.parquet`, `truth_scale_bars.parquet`,
`truth_poses.parquet` (the achieved pose of every image) and `truth_image_points.parquet` (the
true projected centres of every target in every image).

Resume: the stage is written in the store's stable partial directory. A station is complete
once its record `stations/<station>.json` exists (written last, atomically, after its images);
a station being acquired has a marker `stations/<station>.started` (written before the platform
moves). After a crash or `kill -9`, a rerun keeps every complete station as it is, bit for bit
(its images and records are not touched again), and acquires the station that was cut off
again from the start: the platform drives to it anew, so its achieved pose, and therefore its
images, are those of the new attempt (a real platform would not stop where it stopped before),
and its rows in `images.parquet` say so: `interrupted_attempts` (attempts cut off before the one
kept) is >= 1 for it and 0 for every other station. Nothing is lost and nothing is duplicated;
stations after the interrupted one are acquired as in any run (their noise depends on
(seed, station) only), but the guarantee is the one above, not equality with an uninterrupted
acquisition.

Replay: the stored images are outside inputs (see `tasks.stage`): each is read once, hashed as
read, and refused if it no longer has the sha256 that the stage's key records.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from devices.camera import Camera, CameraConfig, CameraSettings
from devices.camera_backends import make_camera
from devices.config import DevicesConfig
from devices.modbus import DeviceLog
from devices.platform import Platform, Station
from devices.platform_backends import open_platform
from devices.sim.camera import SimulatedCamera
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.geometry.kinematics import PlatformMount, pose_record, world_from_rig
from ivmp_core.params import Params
from ivmp_core.simulation.imaging import RenderParams
from ivmp_core.simulation.scene import SceneParams, build_scene
from tasks.parallel import compute_pool
from tasks.progress import Progress
from tasks.sources.image_files import refuse_duplicate_rows, write_image
from tasks.sources.replay import ReplaySource, replay_images
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.scene_truth import write_scene_truth
from tasks.storage.schemas import DEVICE_LOG, IMAGES, STATIONS, TRUTH_IMAGE_POINTS, TRUTH_POSES
from tasks.storage.store import (
    OutsideInput,
    StageRef,
    StageWriter,
    Store,
    sha256_file,
    write_json_atomic,
)


class AcquireParams(Params):
    """`[acquire]`: devices (simulated on ptys, or real ports), cameras, rendering, seed."""

    # True: start the device simulators and render at the achieved pose (with truth). False: the
    # ports of `devices` and the camera backends of `cameras` (a "sim" backend then renders at
    # the pose the devices read back).
    simulate: bool = True
    devices: DevicesConfig = DevicesConfig()
    time_scale: float = 50.0  # simulated seconds per wall second (simulation only)
    camera: CameraSettings = CameraSettings()
    cameras: CameraConfig = CameraConfig()
    render: RenderParams = RenderParams()
    image_format: Literal["png", "tiff"] = "png"
    seed: int = 0
    replay: ReplaySource | None = None  # set: replay stored images, no devices, no plan

    def fast_simulation(self) -> AcquireParams:
        """Simulated physics `time_scale` x faster, driver timeouts and polling tightened to match
        (ptys answer in milliseconds): for demos and tests with simulated devices."""
        from devices.sim.simulator_set import quick_config

        return self.model_copy(update={"devices": quick_config(self.devices, self.time_scale)})


def _outside(params: AcquireParams, runtime: Any) -> list[OutsideInput]:
    """The replayed image files (none when devices are driven)."""
    if params.replay is None:
        return []
    return [
        OutsideInput(f"{f.camera}/{f.station_id}", f.path, f.sha256) for f in params.replay.files
    ]


# v2: replayed images record their grey_conversion (a colour file is converted on acquisition).
SPEC = StageSpec("acquire", 2, outside=_outside, volatile_files=("device_log.parquet",))


def _station_seed(seed: int, station_id: int) -> int:
    return int(np.random.SeedSequence([seed, station_id]).generate_state(1)[0])


def _pose(fields: dict[str, float], mount: PlatformMount) -> np.ndarray:
    """world_from_rig from the seven station fields (achieved truth, or device readbacks)."""
    return world_from_rig(
        fields["agv_x_mm"],
        fields["agv_y_mm"],
        fields["agv_heading_deg"],
        fields["lift_height_mm"],
        fields["pan_deg"],
        fields["tilt_deg"],
        fields["roll_deg"],
        mount,
    )


@dataclass
class _Exposure:
    """A station triggered, its frames not yet read (simulated ones are rendering meanwhile)."""

    station_id: int
    commanded: Station
    trigger: Any
    true: dict[str, float] | None
    cams: dict[str, Camera]
    own_cams: bool  # per-station simulated cameras, closed once read
    log: list[Any]


def _trigger_station(
    row: dict[str, Any],
    platform: Platform,
    sims: Any | None,
    cameras: dict[str, Camera] | None,
    scene: Any,
    rig: Rig,
    mount: PlatformMount,
    params: AcquireParams,
) -> _Exposure:
    """Trigger both cameras at the station the platform stands at (`row`).

    Simulated (`sims` given): both cameras render at the *achieved* pose, which is also the
    truth. Devices from config (`cameras` given): the configured camera backends capture; a
    simulated backend renders at the pose the devices read back (no truth is known).
    """
    station_id = int(row["station_id"])
    trigger = platform.trigger()
    true = sims.truth_at(trigger.counter) if sims is not None else None
    pose_fields = true if true is not None else trigger.readback.as_dict()
    pose = _pose(pose_fields, mount)
    if cameras is None:
        # One camera object per station, seeded by station: the noise never depends on how
        # many frames came before, so a resumed acquisition reproduces the same images.
        station_cams: dict[str, Camera] = {}
        for cam_name in CAMERAS:
            station_cams[cam_name] = SimulatedCamera(
                scene,
                rig,
                cam_name,
                params.render,
                seed=_station_seed(params.seed, station_id),
                executor=compute_pool.executor(),
            )
            station_cams[cam_name].open()
            station_cams[cam_name].configure(params.camera)
    else:
        station_cams = cameras
    # Both cameras are triggered before either is read, as by the rig's trigger line: simulated
    # ones render meanwhile, one per core, while the platform drives on to the next station.
    for cam in station_cams.values():
        if isinstance(cam, SimulatedCamera):
            cam.set_rig_pose(pose)
        cam.trigger()
    return _Exposure(
        station_id,
        Station.from_mapping(row),
        trigger,
        true,
        station_cams,
        cameras is None,
        platform.log.drain(),
    )


def _read_station(exposure: _Exposure, params: AcquireParams, out: Path) -> dict[str, Any]:
    """Read both cameras' frames of a triggered station; write the images."""
    station_id, commanded, trigger, true = (
        exposure.station_id,
        exposure.commanded,
        exposure.trigger,
        exposure.true,
    )
    images, truth_points, poses = [], [], []
    for cam_name in CAMERAS:
        cam = exposure.cams[cam_name]
        frame = cam.grab()
        if exposure.own_cams:
            cam.close()
        image_id = f"s{station_id:03d}_{cam_name}"
        rel = f"images/{image_id}.{params.image_format}"
        tmp = out / f"images/.{image_id}.tmp.{params.image_format}"
        tmp.parent.mkdir(parents=True, exist_ok=True)
        write_image(tmp, frame.image)
        os.replace(tmp, out / rel)
        images.append(
            {
                "image_id": image_id,
                "station_id": station_id,
                "camera": cam_name,
                "path": rel,
                "sha256": sha256_file(out / rel),
                "width_px": int(frame.image.shape[1]),
                "height_px": int(frame.image.shape[0]),
                "bit_depth": int(frame.image.dtype.itemsize * 8),
                "frame_t_ns": int(frame.timestamp_ns),
                **{f"commanded_{k}": float(v) for k, v in commanded.as_dict().items()},
                **trigger.as_dict(),
            }
        )
        if true is not None:
            truth = frame.meta["truth"]
            truth_points.append(
                truth.assign(image_id=image_id, target_id=truth["target_id"].astype(str))
            )
            poses.append(
                {
                    "image_id": image_id,
                    "station_id": station_id,
                    "camera": cam_name,
                    **pose_record(frame.meta["cam_from_world"]),
                    **{f"true_{k}": float(v) for k, v in true.items() if k not in ("t_ns",)},
                }
            )
    return {"images": images, "truth_points": truth_points, "poses": poses}


def _compute(
    writer: StageWriter,
    params: AcquireParams,
    inputs: dict[str, StageRef],
    store: Store,
    *,
    quiet: bool = False,
) -> None:
    if params.replay is not None:
        replay_images(writer, params.replay, params.image_format)
        return
    plan_ref = inputs["plan"]
    plan_params = store.read_manifest(plan_ref)["parameters"]
    scene = build_scene(SceneParams.model_validate(plan_params["scene"]))
    rig = Rig.model_validate(plan_params["rig"])
    mount = PlatformMount()
    stations = store.read_table(plan_ref, STATIONS)
    out = writer.path
    done_dir = out / "stations"
    done_dir.mkdir(exist_ok=True)
    done = {p.stem for p in done_dir.glob("*.json")}
    for tmp in (out / "images").glob(".*.tmp.*"):  # an image cut off before its rename
        tmp.unlink()
    records: list[dict[str, Any]] = [
        {str(k): v for k, v in r.items()} for r in stations.to_dict(orient="records")
    ]
    todo = [r for r in records if f"{int(r['station_id']):03d}" not in done]
    progress = Progress("acquire", len(stations), unit="station")
    if todo:
        with contextlib.ExitStack() as stack:
            platform, sims = stack.enter_context(
                open_platform(
                    params.devices, simulate=params.simulate, seed=params.seed, log=DeviceLog()
                )
            )
            cameras = None
            if not params.simulate:  # the camera backends named in the device config
                cameras = {}
                for name in CAMERAS:
                    cam = make_camera(
                        params.cameras,
                        name,
                        scene=scene,
                        rig=rig,
                        render=params.render,
                        executor=compute_pool.executor(),
                    )
                    cameras[name] = stack.enter_context(cam)
                    cameras[name].configure(params.camera)
            # Each station: trigger where the platform stands, drive on to the next station
            # while the frames are read (simulated: rendered), then store the station.
            # Attempts cut off before this one, per station (from the marker a killed run left).
            cut_off = {int(todo[0]["station_id"]): _start_station(todo[0], done_dir, platform)}
            for i, row in enumerate(todo, 1):
                exposure = _trigger_station(row, platform, sims, cameras, scene, rig, mount, params)
                if i < len(todo):
                    cut_off[int(todo[i]["station_id"])] = _start_station(
                        todo[i], done_dir, platform
                    )
                result = _read_station(exposure, params, out)
                sid = f"{exposure.station_id:03d}"
                marker = done_dir / f"{sid}.started"
                for image in result["images"]:
                    image["interrupted_attempts"] = cut_off[exposure.station_id]
                if result["truth_points"]:
                    pd.concat(result["truth_points"], ignore_index=True).to_parquet(
                        done_dir / f"{sid}_truth.parquet"
                    )
                DeviceLog.to_frame(exposure.log).to_parquet(done_dir / f"{sid}_log.parquet")
                # The station record is written last: it is what marks the station complete.
                write_json_atomic(
                    done_dir / f"{sid}.json", {"images": result["images"], "poses": result["poses"]}
                )
                marker.unlink()
                if not quiet:
                    progress.update(len(done) + i)
        progress.close()
    _consolidate(writer, done_dir, scene if params.simulate else None)


def _start_station(row: dict[str, Any], done_dir: Path, platform: Platform) -> int:
    """Mark the station as being acquired (first: a kill from here on means it is acquired
    again), then drive the platform to it; returns the attempts at it cut off before."""
    marker = done_dir / f"{int(row['station_id']):03d}.started"
    attempts = _cut_off_attempts(marker)
    write_json_atomic(marker, {"attempts_cut_off": attempts})
    platform.move_to(Station.from_mapping(row))
    return attempts


def _cut_off_attempts(marker: Path) -> int:
    """How many earlier attempts at this station were cut off (a marker left by a killed run)."""
    if not marker.is_file():
        return 0
    try:
        return int(json.loads(marker.read_text())["attempts_cut_off"]) + 1
    except (OSError, ValueError, KeyError, TypeError):
        return 1


def _consolidate(writer: StageWriter, done_dir: Path, scene: Any | None) -> None:
    """Turn the per-station records into the stage's tables and remove the scratch files."""
    records = [json.loads(p.read_text()) for p in sorted(done_dir.glob("*.json"))]
    images = pd.DataFrame([img for r in records for img in r["images"]])
    refuse_duplicate_rows(images, "sha256")  # a camera that served a stale frame
    logs = [pd.read_parquet(p) for p in sorted(done_dir.glob("*_log.parquet"))]
    writer.write_table(IMAGES, images)
    writer.write_table(DEVICE_LOG, pd.concat(logs, ignore_index=True))
    if scene is None:  # devices and cameras from config: nothing is known to be true
        for p in done_dir.iterdir():
            p.unlink()
        done_dir.rmdir()
        return
    poses = pd.DataFrame([p for r in records for p in r["poses"]])
    truth = pd.concat(
        [pd.read_parquet(p) for p in sorted(done_dir.glob("*_truth.parquet"))], ignore_index=True
    )
    writer.write_table(TRUTH_POSES, poses)
    writer.write_table(TRUTH_IMAGE_POINTS, truth)
    write_scene_truth(writer, scene)
    for p in done_dir.iterdir():
        p.unlink()
    done_dir.rmdir()


def run(
    store_root: str,
    params: AcquireParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
    quiet: bool = False,
) -> StageResult:
    return run_stage(
        Store(store_root),
        SPEC,
        params,
        inputs,
        _compute,
        refresh=refresh,
        resumable=True,
        quiet=quiet,
    )
