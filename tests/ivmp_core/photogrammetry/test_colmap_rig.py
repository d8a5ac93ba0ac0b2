"""Our camera model and rig as pycolmap objects: identical projections, the 0.5 px shift, round trips."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CameraIntrinsics, Rig, default_rig, project
from ivmp_core.geometry.kinematics import rotation_from_rotvec, transform
from ivmp_core.photogrammetry.colmap_rig import (
    COLMAP_PIXEL_OFFSET_PX,
    FULL_OPENCV_FIXED_PARAM_IDXS,
    camera_from_colmap,
    camera_sensor,
    camera_to_colmap,
    from_colmap_pixels,
    rig_from_colmap,
    rig_to_colmap,
    rigid_from_colmap,
    rigid_to_colmap,
    to_colmap_pixels,
)

STRONG = (-0.12, 0.08, 4e-4, -3e-4, -0.02)  # k3 != 0: must be carried exactly


def _points_in_view(camera: CameraIntrinsics, n: int = 400, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.7, 0.7, size=(n, 2)) * camera.width_px / 2 / camera.fx_px
    z = rng.uniform(1500.0, 4000.0, size=n)
    return np.column_stack([xy[:, 0] * z, xy[:, 1] * z * 0.7, z])


@pytest.mark.parametrize("dist", [STRONG, (-0.045, 0.012, 2.0e-5, -1.5e-5, 0.0)])
def test_colmap_camera_projects_as_ours(dist: tuple[float, ...]) -> None:
    cam = CameraIntrinsics(fx_px=4300.0, fy_px=4301.5, cx_px=3290.2, cy_px=2188.7, dist=dist)
    pts = _points_in_view(cam)
    ours, _ = project(pts, np.eye(4), cam)
    assert np.isfinite(ours).all()
    theirs = from_colmap_pixels(camera_to_colmap(cam, 1).img_from_cam(pts))
    np.testing.assert_allclose(theirs, ours, atol=1e-9, rtol=0)


def test_pixel_offset_is_half_a_pixel_and_explicit() -> None:
    cam = CameraIntrinsics(fx_px=1000.0, fy_px=1000.0, cx_px=10.0, cy_px=20.0)
    colmap = camera_to_colmap(cam, 7)
    # The optical axis hits our (cx, cy) = COLMAP's (cx + 0.5, cy + 0.5).
    on_axis = colmap.img_from_cam(np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(on_axis, [[10.5, 20.5]], atol=1e-12)
    assert COLMAP_PIXEL_OFFSET_PX == 0.5
    uv = np.array([[0.0, 0.0], [3.25, 7.5]])
    np.testing.assert_array_equal(to_colmap_pixels(uv), uv + 0.5)
    np.testing.assert_array_equal(from_colmap_pixels(to_colmap_pixels(uv)), uv)


def test_unprojection_matches_ours() -> None:
    cam = CameraIntrinsics(dist=STRONG)
    pts = _points_in_view(cam, seed=3)
    uv, _ = project(pts, np.eye(4), cam)
    xy = camera_to_colmap(cam, 1).cam_from_img(to_colmap_pixels(uv))
    np.testing.assert_allclose(xy, pts[:, :2] / pts[:, 2:], atol=1e-10)


def test_camera_round_trip_and_rational_terms_refused() -> None:
    cam = CameraIntrinsics(fx_px=4321.0, cx_px=3000.25, dist=STRONG, pixel_um=5.5)
    colmap = camera_to_colmap(cam, 1)
    assert camera_from_colmap(colmap, pixel_um=5.5) == cam
    params = np.asarray(colmap.params).copy()
    params[FULL_OPENCV_FIXED_PARAM_IDXS[0]] = 1e-3
    colmap.params = params
    with pytest.raises(InputError, match="k4..k6"):
        camera_from_colmap(colmap, pixel_um=5.5)
    with pytest.raises(InputError, match="SIMPLE_RADIAL"):
        camera_from_colmap(
            pycolmap.Camera(model="SIMPLE_RADIAL", width=10, height=10, params=[5, 5, 5, 0]), 5.5
        )


def test_rig_projects_the_assistant_through_sensor_from_rig() -> None:
    rig = default_rig("full")
    colmap = rig_to_colmap(rig)
    assert colmap.rig.is_ref_sensor(camera_sensor("main"))
    rig_from_world = transform(rotation_from_rotvec([0.1, -0.2, 0.05]), [100.0, -50.0, 2500.0])
    pts = np.column_stack(
        [
            np.random.default_rng(0).uniform(-1200, 1200, 300),
            np.random.default_rng(1).uniform(-800, 800, 300),
            np.zeros(300),
        ]
    )
    frame = pycolmap.Frame(frame_id=1, rig_id=colmap.rig.rig_id)
    frame.rig = colmap.rig
    frame.rig_from_world = rigid_to_colmap(rig_from_world)
    for cam in ("main", "assistant"):
        cam_from_world = frame.sensor_from_world(camera_sensor(cam))
        ours, _ = project(pts, rig.cam_from_rig(cam) @ rig_from_world, rig.intrinsics(cam))
        ok = np.isfinite(ours).all(axis=1)
        assert ok.sum() > 50
        theirs = from_colmap_pixels(colmap.cameras[cam].img_from_cam(cam_from_world * pts[ok]))
        np.testing.assert_allclose(theirs, ours[ok], atol=1e-9, rtol=0)


def test_rig_round_trip() -> None:
    rig = default_rig("half")
    colmap = rig_to_colmap(rig)
    back = rig_from_colmap(colmap.cameras, colmap.rig, rig)
    assert back.main == rig.main and back.assistant == rig.assistant
    np.testing.assert_allclose(back.assistant_from_main, rig.assistant_from_main, atol=1e-12)
    m = transform(rotation_from_rotvec([0.3, 0.1, -0.2]), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(rigid_from_colmap(rigid_to_colmap(m)), m, atol=1e-14)
    assert isinstance(back, Rig)
