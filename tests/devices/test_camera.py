"""Camera interface: simulated, replay, OpenCV and GenICam backends."""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from devices.camera import (
    CameraBackendMissingError,
    CameraConfig,
    CameraError,
    CameraSettings,
)
from devices.camera_backends import make_camera
from devices.camera_genicam import GenICamCamera
from devices.camera_opencv import OpenCVCamera
from devices.camera_replay import ReplayCamera
from devices.sim.camera import SimulatedCamera
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.geometry.kinematics import PlatformMount, invert, world_from_rig
from ivmp_core.simulation.scene import SceneParams, build_scene


@pytest.fixture(scope="module")
def sim():
    scene = build_scene(SceneParams())
    rig = default_rig("quick")
    pose = world_from_rig(1432.4, -2500.0, 0.0, 1550.0, 45.0, 0.0, 0.0, PlatformMount())
    return scene, rig, pose


def test_simulated_rig_exposes_at_the_supplied_pose(sim):
    scene, rig, pose = sim
    cams = {name: SimulatedCamera(scene, rig, name, seed=7) for name in ("main", "assistant")}
    for cam in cams.values():
        cam.open()
        cam.configure(CameraSettings())
        cam.set_rig_pose(pose)
        cam.trigger()
    frames = {name: cam.grab() for name, cam in cams.items()}
    for name, frame in frames.items():
        assert frame.image.shape == (1096, 1644) and frame.image.dtype == np.uint8
        expected = rig.cam_from_rig(name) @ invert(pose)
        np.testing.assert_allclose(frame.meta["cam_from_world"], expected, atol=1e-12)
        assert len(frame.meta["truth"]) > 20
        assert frame.frame_id == 0 and frame.camera == name
    assert not np.array_equal(frames["main"].image, frames["assistant"].image)
    # Same seed, same frame number: the same image (noise included).
    with SimulatedCamera(scene, rig, "main", seed=7) as again:
        again.set_rig_pose(pose)
        again.trigger()
        np.testing.assert_array_equal(again.grab().image, frames["main"].image)
    for cam in cams.values():
        cam.close()
        assert not cam.is_open


def test_simulated_camera_renders_the_same_image_in_a_worker_process(sim):
    """With an executor the render starts at the trigger, in another process: same pixels."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    scene, rig, pose = sim
    images = {}
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        for executor in (None, pool):
            with SimulatedCamera(scene, rig, "assistant", seed=3, executor=executor) as cam:
                cam.set_rig_pose(pose)
                cam.trigger()
                cam.trigger()  # two frames pending: each renders with its own frame id's noise
                images[executor is None] = [cam.grab().image, cam.grab().image]
    for inline, pooled in zip(images[True], images[False], strict=True):
        np.testing.assert_array_equal(inline, pooled)
    assert not np.array_equal(*images[True])


def test_simulated_exposure_scales_the_light(sim):
    scene, rig, pose = sim
    with SimulatedCamera(scene, rig, "main") as cam:
        cam.set_rig_pose(pose)
        means = []
        for exposure in (5000.0, 10000.0, 20000.0):
            cam.configure(CameraSettings(exposure_us=exposure))
            cam.trigger()
            means.append(float(cam.grab().image.mean()))
        assert means[0] < means[1] < means[2]


def test_camera_misuse_is_reported(sim):
    scene, rig, pose = sim
    cam = SimulatedCamera(scene, rig, "main")
    with pytest.raises(CameraError, match="before open"):
        cam.trigger()
    cam.open()
    with pytest.raises(CameraError, match="set_rig_pose"):
        cam.trigger()
    with pytest.raises(CameraError, match="without a pending trigger"):
        cam.grab()
    with pytest.raises(CameraError, match="finite 4x4"):
        cam.set_rig_pose(np.eye(3))
    cam.close()
    with pytest.raises(InputError, match="scene and the rig"):
        make_camera(CameraConfig(backend="sim"), "main")


def test_replay_serves_a_folder_in_order(tmp_path):
    images = []
    for k in range(3):
        img = np.full((40, 60), 10 * k, np.uint16 if k == 1 else np.uint8)
        cv2.imwrite(str(tmp_path / f"s{k:03d}_main.png"), img)
        cv2.imwrite(str(tmp_path / f"s{k:03d}_assistant.png"), img + 1)
        images.append(img)
    cam = make_camera(
        CameraConfig(
            backend="replay", replay_folder=str(tmp_path), replay_pattern="*_{camera}.png"
        ),
        "main",
    )
    assert isinstance(cam, ReplayCamera) and cam.remaining == 3
    with cam:
        for k in range(3):
            cam.trigger()
            frame = cam.grab()
            np.testing.assert_array_equal(frame.image, images[k])
            assert frame.image.dtype == images[k].dtype
            assert frame.meta["path"].endswith(f"s{k:03d}_main.png")
        with pytest.raises(CameraError, match="exhausted"):
            cam.trigger()
    with pytest.raises(CameraError, match="no matching images"):
        ReplayCamera.from_folder(tmp_path, "*.tif", "main").open()
    with pytest.raises(CameraError, match="missing"):
        ReplayCamera([tmp_path / "nope.png"], "main").open()


def test_opencv_backend_reports_a_missing_device(tmp_path):
    cam = make_camera(
        CameraConfig(backend="opencv", opencv_source=str(tmp_path / "none.avi")), "main"
    )
    assert isinstance(cam, OpenCVCamera)
    with pytest.raises(CameraError, match="cannot open"):
        cam.open()


def test_opencv_backend_reads_a_video_file(tmp_path):
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (64, 48))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for k in range(3):
        writer.write(np.full((48, 64, 3), 60 * k + 20, np.uint8))
    writer.release()
    with OpenCVCamera(path, "main") as cam:
        cam.configure(CameraSettings())
        levels = []
        for _ in range(3):
            cam.trigger()
            frame = cam.grab()
            assert frame.image.shape == (48, 64) and frame.image.ndim == 2
            levels.append(float(frame.image.mean()))
        assert levels[0] < levels[1] < levels[2]


@pytest.mark.skipif(
    importlib.util.find_spec("harvesters") is not None, reason="harvesters installed"
)
def test_genicam_backend_needs_its_extra():
    cam = make_camera(
        CameraConfig(backend="genicam", genicam_cti="/opt/vendor/producer.cti"), "main"
    )
    assert isinstance(cam, GenICamCamera)
    with pytest.raises(CameraBackendMissingError, match=r"ivmp\[genicam\]"):
        cam.open()
    with pytest.raises(InputError, match="genicam_cti"):
        make_camera(CameraConfig(backend="genicam"), "main")
