"""Camera model (OpenCV-compatible Brown distortion), rig and the platform kinematics chain."""

from __future__ import annotations

import cv2
import numpy as np
import pydantic
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import (
    CameraIntrinsics,
    Rig,
    default_rig,
    distort,
    normalized_to_pixels,
    pixels_to_normalized,
    project,
    undistort,
    undistort_pixels,
)
from ivmp_core.geometry.kinematics import (
    PlatformMount,
    apply,
    invert,
    pose_record,
    quaternion_from_rotation,
    rotation_from_rotvec,
    transform,
    world_from_rig,
)

STRONG = (-0.12, 0.08, 4e-4, -3e-4, -0.02)


def _grid_over_frame(camera: CameraIntrinsics, n: int = 41) -> np.ndarray:
    u, v = np.meshgrid(
        np.linspace(0, camera.width_px - 1, n), np.linspace(0, camera.height_px - 1, n)
    )
    return np.stack([u.ravel(), v.ravel()], axis=1)


@pytest.mark.parametrize("dist", [(0, 0, 0, 0, 0), default_rig().main.dist, STRONG])
def test_distortion_round_trip(dist):
    camera = CameraIntrinsics(dist=dist)
    uv = _grid_over_frame(camera)  # includes the corners, the hardest place
    back = normalized_to_pixels(pixels_to_normalized(uv, camera), camera)
    assert np.abs(back - uv).max() < 1e-9
    xy = np.random.default_rng(0).uniform(-0.8, 0.8, (2000, 2)) * [1.0, 0.7]
    assert np.abs(undistort(distort(xy, dist), dist) - xy).max() < 1e-12


def test_projection_matches_opencv():
    camera = CameraIntrinsics(dist=STRONG, cx_px=3300.7, cy_px=2180.2, fy_px=4365.0)
    rng = np.random.default_rng(1)
    pts = np.c_[
        rng.uniform(-2000, 2000, 300), rng.uniform(-1400, 1400, 300), rng.uniform(2000, 6000, 300)
    ]
    pose = transform(rotation_from_rotvec([0.05, -0.3, 0.02]), [100.0, -50.0, 300.0])
    ours, depth = project(pts, pose, camera)
    rvec, _ = cv2.Rodrigues(pose[:3, :3])
    theirs, _ = cv2.projectPoints(pts, rvec, pose[:3, 3], camera.matrix, np.array(camera.dist))
    ok = (depth > 0) & np.isfinite(ours[:, 0])
    assert ok.sum() > 250  # a few fall outside the field where the polynomial is trusted
    np.testing.assert_allclose(ours[ok], theirs.reshape(-1, 2)[ok], atol=1e-8)
    # And OpenCV's own undistortion agrees with ours (to its iteration tolerance).
    uv = theirs.reshape(-1, 2)[ok][:50]
    cv_ideal = cv2.undistortPoints(
        uv.reshape(-1, 1, 2),
        camera.matrix,
        np.array(camera.dist),
        R=None,
        P=camera.matrix,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12),
    ).reshape(-1, 2)
    np.testing.assert_allclose(undistort_pixels(uv, camera), cv_ideal, atol=1e-4)


def test_default_camera_is_the_papers():
    camera = default_rig().main
    assert (camera.width_px, camera.height_px) == (6576, 4384)
    assert camera.focal_mm == pytest.approx(24.0)
    fov = camera.fov_deg
    assert fov[0] == pytest.approx(74.0, abs=0.1) and fov[1] == pytest.approx(53.3, abs=0.1)


def test_binning_keeps_the_geometry():
    full = default_rig().main
    quick = default_rig("quick").main
    assert (quick.width_px, quick.height_px) == (1644, 1096)
    pts = np.array([[300.0, -200.0, 3000.0], [-1500.0, 900.0, 4000.0]])
    uv_full, _ = project(pts, np.eye(4), full)
    uv_quick, _ = project(pts, np.eye(4), quick)
    np.testing.assert_allclose(uv_quick, (uv_full + 0.5) / 4 - 0.5, atol=1e-9)
    with pytest.raises(InputError):
        full.binned(5)


def test_rig_relative_pose_follows_the_mount():
    rig = default_rig()
    a_from_m = rig.assistant_from_main
    baseline = np.linalg.norm(invert(a_from_m)[:3, 3])
    assert baseline == pytest.approx(1000.0)
    axis_m = np.array([0.0, 0.0, 1.0])
    axis_a_in_m = invert(a_from_m)[:3, :3] @ axis_m
    assert np.degrees(np.arccos(axis_a_in_m @ axis_m)) == pytest.approx(16.0)
    # Both optical axes converge in front of the rig: the assistant sits to the main's right.
    assert invert(a_from_m)[0, 3] > 0
    with pytest.raises(pydantic.ValidationError, match="rotation"):
        Rig(R=((1, 0, 0), (0, 1, 0), (0, 0, -1)))


def test_kinematics_chain_points_the_rig():
    mount = PlatformMount()
    # Platform yawed 45 deg from the AGV heading (+x): bisector at 45 deg between +x and +y.
    pose = world_from_rig(1000.0, -2500.0, 0.0, 1550.0, 45.0, 0.0, 0.0, mount)
    main_axis = pose[:3, :3] @ [0.0, 0.0, 1.0]
    bisector_yaw = np.degrees(np.arctan2(main_axis[1], main_axis[0])) + mount.rig_yaw_deg
    assert bisector_yaw == pytest.approx(45.0)
    assert main_axis[2] == pytest.approx(0.0, abs=1e-12)
    # The rotation centre is at the lift height; the main camera 500 mm to its left.
    centre = pose[:3, 3]
    assert centre[2] == pytest.approx(1550.0)
    left = np.array([-np.sin(np.radians(45)), np.cos(np.radians(45)), 0.0])
    np.testing.assert_allclose(
        centre - np.array([1000.0, -2500.0, 1550.0]), 500.0 * left, atol=1e-9
    )
    # Image "down" is world down at zero roll; roll 90 deg makes the baseline vertical.
    assert (pose[:3, :3] @ [0.0, 1.0, 0.0])[2] == pytest.approx(-1.0)
    rolled = world_from_rig(1000.0, -2500.0, 0.0, 1550.0, 45.0, 0.0, 90.0, mount)
    assert rolled[2, 3] == pytest.approx(1550.0 + 500.0)
    pitched = world_from_rig(
        0.0, 0.0, 0.0, 1000.0, 0.0, 30.0, 0.0, mount.model_copy(update={"rig_yaw_deg": 0.0})
    )
    assert (pitched[:3, :3] @ [0.0, 0.0, 1.0])[2] == pytest.approx(np.sin(np.radians(30)))


def test_transform_helpers():
    r = rotation_from_rotvec([0.3, -0.2, 0.9])
    m = transform(r, [1.0, 2.0, 3.0])
    pts = np.random.default_rng(2).normal(size=(5, 3))
    np.testing.assert_allclose(apply(invert(m), apply(m, pts)), pts, atol=1e-12)
    q = quaternion_from_rotation(r)
    rvec, _ = cv2.Rodrigues(r)
    angle = np.linalg.norm(rvec)
    np.testing.assert_allclose(
        q, np.r_[np.cos(angle / 2), np.sin(angle / 2) * rvec.ravel() / angle], atol=1e-12
    )
    rec = pose_record(m)
    assert [rec[k] for k in ("tx_mm", "ty_mm", "tz_mm")] == [1.0, 2.0, 3.0]
    np.testing.assert_allclose([rec[k] for k in ("qw", "qx", "qy", "qz")], q)


@pytest.mark.parametrize(
    "rotation",
    [
        rotation_from_rotvec([np.pi * 0.999, 0.0, 0.0]),
        np.diag([-1.0, 1.0, -1.0]),
        rotation_from_rotvec([0.1, 2.0, -1.0]),
    ],
)
def test_quaternion_round_trip(rotation):
    w, x, y, z = quaternion_from_rotation(rotation)
    back = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(back, rotation, atol=1e-12)
    assert w >= 0.0


def test_points_beyond_the_trusted_field_do_not_fold_into_the_image():
    camera = CameraIntrinsics(dist=(-0.1, 0.0, 0.0, 0.0, 0.0))
    far_off = np.array([[3000.0, 0.0, 1000.0]])  # 71.6 deg off-axis, beyond the frame
    folded = normalized_to_pixels(np.array([[3.0, 0.0]]), camera)[0]
    assert 0 <= folded[0] < camera.width_px  # what the bare polynomial would claim
    uv, depth = project(far_off, np.eye(4), camera)
    assert np.isnan(uv).all() and depth[0] == 1000.0


def test_max_field_r2_is_cached_per_intrinsics_and_exact() -> None:
    from ivmp_core.geometry.camera_model import undistort

    def direct(c: CameraIntrinsics) -> float:  # the uncached formula
        w, h = c.width_px - 1.0, c.height_px - 1.0
        corners = np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])
        xd = (corners - [c.cx_px, c.cy_px]) / [c.fx_px, c.fy_px]
        return float((undistort(xd, c.dist) ** 2).sum(axis=1).max() * 1.25**2)

    plain = CameraIntrinsics()
    barrel = CameraIntrinsics(dist=(-0.05, 0.01, 0.0, 0.0, 0.0))
    for cam in (plain, barrel, plain, barrel):
        assert cam.max_field_r2 == direct(cam)  # bit for bit, whatever was cached before
    assert barrel.max_field_r2 > plain.max_field_r2  # barrel distortion: a wider field
